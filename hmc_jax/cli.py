"""Command line: ``hmc-jax run | campaign | search | rare | margin | report | replay | compare | keys | info``.

Exit codes: 0 success; 2 bad input: a study key, an argument, an unusable ``--out``, a
damaged or changed input file (one line naming it and what is allowed; nothing is
written); 1 a failure while running (a full disk, a read error: one line naming the
path; the folder stays resumable); 130 / 143 stopped by Ctrl-C / SIGTERM (one line
saying how to resume, :mod:`hmc_jax.interrupt`). Never a traceback, unless
``HMC_JAX_TRACEBACK=1`` asks for one with an unexpected error.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import traceback
from pathlib import Path

from . import interrupt
from .errors import CampaignError, CampaignIncomplete, HmcError


class _Progress:
    """tqdm bar over control steps (steps/s and ETA)."""

    def __init__(self, name):
        self.name, self.bar = name, None

    def __call__(self, k, n):
        if self.bar is None:
            from tqdm import tqdm
            self.bar = tqdm(total=n, desc=f"  {self.name}", unit="step", file=sys.stderr,
                            mininterval=1.0)
        self.bar.update(k - self.bar.n)
        if k == n:
            self.bar.close()


def _cmd_run(args) -> int:
    from . import study as study_mod
    # Validate every study before running any, so bad input writes nothing.
    studies = [(p, study_mod.load(p)) for p in args.studies]
    names = [s.study.name for _, s in studies]
    if len(studies) > 1 and len(set(names)) != len(names):
        raise HmcError(f"study.name values {names!r}: must differ when several studies "
                       "are run into one --out folder")
    from .files import check_replaceable
    from .runner import RUN_FILES
    # every output folder checked once, before any study runs (replace_folder guards
    # each write again for library callers of run_study)
    for _, st in studies:
        check_replaceable(Path(args.out) if len(studies) == 1 else Path(args.out) / st.study.name,
                          "--out", RUN_FILES)
    interrupt.set_message(lambda signum: "the study being run was not written (only the "
                                         "studies reported finished above are in "
                                         f"{str(args.out)!r})",
                          after_progress_bar=not args.quiet)
    from .runner import run_study
    for path, st in studies:
        out = Path(args.out) if len(studies) == 1 else Path(args.out) / st.study.name
        print(f"{path} -> {out}", file=sys.stderr)
        v = st.vehicle
        if v.operating_point is not None:
            print(f"  {v.name}: {v.operating_point(st)['summary']}", file=sys.stderr)
        m = run_study(st, out, progress=None if args.quiet else _Progress(st.study.name))
        print(f"  {_summary_line(st, m)}", file=sys.stderr)
    return 0


def _summary_line(st, m: dict) -> str:
    """The run's one-line summary: each requirement's metric (the study's vehicle names
    them) and whether every requirement is met."""
    from .study.requirements import requirements
    parts = [f"{r.column}={m[r.column]:.4g}" if isinstance(m.get(r.column), (int, float))
             else f"{r.column}=n/a" for r in requirements(st)]
    return ("  ".join(parts) + f"  fallbacks={m['lmi_fallback_steps']}  "
            f"claims met: {m['claims']['all']}")


def _cmd_campaign(args) -> int:
    from .campaign import folder
    from .campaign.run import run_campaign
    traj = _indices("--trajectories", args.trajectories)
    out = args.out
    if out is None:  # default: runs/<study name>/ (the study is validated here first)
        from .study import load
        out = Path("runs") / load(args.study).study.name
        print(f"{args.study} -> {out}", file=sys.stderr)
    interrupt.set_message(
        lambda signum: f"{folder.done_count(Path(out))} draws are stored in {str(out)!r}; "
                       f"the same command resumes the campaign: {folder.command_line()}",
        after_progress_bar=not args.quiet)
    if args.workers is not None and args.scheduler is not None:
        raise CampaignError(f"--workers {args.workers} and --scheduler {args.scheduler!r}: "
                            "give one of them (a new local cluster, or an existing one)")
    path = run_campaign(args.study, out, draws=args.draws, chunk=args.chunk,
                        seed=args.seed, trajectories=traj, progress=not args.quiet,
                        workers=args.workers, scheduler=args.scheduler,
                        compile_cache=args.compile_cache, gradients=args.gradients)
    import pandas as pd
    df = pd.read_parquet(path)
    print(f"{path}: {len(df)} draws, {int(df['passed'].sum())} passed every requirement, "
          f"status counts {df['status'].value_counts().to_dict()}", file=sys.stderr)
    return 0


def _indices(flag: str, text: str) -> list[int]:
    """Comma-separated non-negative integers, or a CampaignError naming ``flag``."""
    parts = [t.strip() for t in (text or "").split(",") if t.strip()]
    try:
        return [int(t) for t in parts]
    except ValueError:
        raise CampaignError(f"{flag} {text!r}: must be comma-separated draw indices "
                            "(integers), e.g. 0,1,2") from None


def _cmd_replay(args) -> int:
    from .analysis.replay import replay
    r = replay(args.dir, args.draw, args.out, alone=args.alone)
    note = r.get("lmi_kernel_note")
    if note:
        print(f"draw {r['draw']}: {note}", file=sys.stderr)
    verdict = ("reproduced" if r["reproduced"] else "NOT reproduced"
               + (" (another LMI path: see above)" if note else "")) if not args.alone \
        else "run alone (agreement about 1e-5 rad, not compared to a tolerance)"
    print(f"draw {r['draw']}: status {r['status_replayed']} (stored {r['status_stored']}), "
          f"largest metric difference {r['max_abs_diff']:.3g} ({r['max_abs_diff_column']}): "
          f"{verdict}; written to {r['out']}", file=sys.stderr)
    return 0 if (r["reproduced"] or args.alone) else 1


def _cmd_report(args) -> int:
    from .analysis.report import write_report
    paths = write_report(args.dir, args.out)
    print("report: " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)
    return 0


def _cmd_compare(args) -> int:
    from .analysis.compare import write_compare
    paths = write_compare(args.dir_a, args.dir_b, args.out)
    res = json.loads(paths["json"].read_text())
    if res.get("comparable") is False:
        print("hmc-jax: warning: the two campaigns are not fully comparable (see "
              "'What differs' in compare.md)", file=sys.stderr)
    for w in res.get("warnings", []):
        print(f"hmc-jax: warning: {w}", file=sys.stderr)
    for r in res["requirements"]:
        flag = "significant" if r["significant"] else "not significant"
        print(f"  {r['requirement']:16s} A {r['pass_rate_a']:.3f}  B {r['pass_rate_b']:.3f}  "
              f"B-A {r['difference']:+.3f}  p = {r['p_value']:.3g} ({flag})", file=sys.stderr)
    print("compare: " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)
    return 0


def _margin(v) -> str:
    """A margin from a manifest (JSON has no -inf: a not-ok draw's margin is null)."""
    return "-inf" if v is None else f"{v:.4g}"


def _read_study(path):
    """``(text, study)`` of a study file, read once for the command."""
    from .study import loads, read_text
    text = read_text(path)
    return text, loads(text, str(path))


def _resumable(what: str, out: Path, quiet: bool) -> None:
    """The interrupt line of a command whose folder resumes (search, rare)."""
    from .robust.output import stored_count
    interrupt.set_message(
        lambda signum: f"{stored_count(out) if out.is_dir() else 0} simulations are stored "
                       f"in {str(out)!r}; the same command resumes the {what}: "
                       f"{_command()}", after_progress_bar=not quiet)


def _command() -> str:
    from .campaign.folder import command_line
    return command_line()


def _cmd_search(args) -> int:
    import json as _json

    if args.each_requirement:
        return _cmd_search_each(args)
    from .robust.search import run_search
    text, study = _read_study(args.study)
    out = Path(args.out) if args.out is not None else Path("runs") / (
        f"{study.study.name}-search" + (f"-{args.requirement}" if args.requirement else ""))
    _resumable("search", out, args.quiet)
    out = run_search(args.study, out, budget=args.budget, population=args.population,
                     seed=args.seed, stop_at_failure=args.stop_at_failure,
                     baseline=not args.no_baseline, progress=not args.quiet,
                     objective=args.objective, requirement=args.requirement,
                     study=study, text=text, refine=args.refine,
                     refine_budget=args.refine_budget)
    m = _json.loads((out / "manifest.json").read_text())
    s, b = m["search"], m["baseline"]
    obj = s.get("objective", "margin")
    print(f"{out}: {s['evaluations']} simulations in {s['generations']} generations "
          f"({s['stopped']}); worst {obj} {_margin(s['best'].get('objective', s['best']['margin']))}"
          f" (margin {_margin(s['best']['margin'])}, {s['best']['requirement']}) at draw "
          f"{s['best']['draw']}; {s['failures']} failing"
          + (f"; plain Monte Carlo with as many simulations: worst {obj} "
             f"{_margin(b['best'].get('objective', b['best']['margin']))}, {b['failures']} "
             "failing" if b else "")
          + f"; replay the worst: hmc-jax replay {out} --draw {s['best']['draw']}",
          file=sys.stderr)
    if args.refine:
        from .robust.refine import REFINE_FILE
        r = _json.loads((out / REFINE_FILE).read_text())
        a, b = r["start"], r["refined"]
        print(f"{out}: refinement (L-BFGS-B on the gradient): worst {r['objective']} "
              f"{_margin(a['objective'])} -> {_margin(b['objective'])} in {r['flights']} "
              f"flights with derivatives ({r['message']}); there: "
              + ", ".join(f"{k} = {v:.5g}" for k, v in b["values"].items()),
              file=sys.stderr)
    return 0


def _cmd_tune(args) -> int:
    from .robust.tune import default_out, run_tune, stored_count
    text, study = _read_study(args.study)
    out = Path(args.out) if args.out is not None else default_out(study)
    interrupt.set_message(
        lambda signum: f"{stored_count(out)} flights are stored in {str(out)!r}; the same "
                       f"command resumes the tune: {_command()}", after_progress_bar=not args.quiet)
    out = run_tune(args.study, out, params=args.params, draws=args.draws, budget=args.budget,
                   population=args.population, seed=args.seed, objective=args.objective,
                   validate_draws=args.validate_draws, validate_seed=args.validate_seed,
                   progress=not args.quiet, study=study, text=text,
                   refine=args.refine, refine_budget=args.refine_budget,
                   refine_radius=args.refine_radius)
    m = json.loads((out / "manifest.json").read_text())
    t, v = m["tune"], m["validation"]

    def line(s):
        return (", ".join(f"{k} = {x:.5g}" for k, x in s["values"].items())
                + f": {s['failures']}/{t['draws']} failing, objective {s['objective']:.5g}")
    print(f"{out}: {t['flights']} flights in {t['generations']} generations of "
          f"{t['population']} x {t['draws']} common draws", file=sys.stderr)
    print(f"  study's own  {line(t['study'])}", file=sys.stderr)
    print(f"  best         {line(t['best'])}", file=sys.stderr)
    if t.get("refine"):
        r = t["refine"]
        print(f"  refine       {r['evaluations']} evaluations x {t['draws']} draws with "
              f"derivatives ({r['message']}): " + (line(r["refined"]) if r["improved"]
                                                   else "no point better than the best"),
              file=sys.stderr)
    if v and v.get("all"):
        a = v["all"]
        print(f"  validation on {v['draws']} fresh draws (seed {v['seed']}): pass rate "
              f"{a['pass_rate_a']:.4f} [{a['ci_a'][0]:.4f}, {a['ci_a'][1]:.4f}] -> "
              f"{a['pass_rate_b']:.4f} [{a['ci_b'][0]:.4f}, {a['ci_b'][1]:.4f}], "
              f"{a['test']}, p = {a['p_value']:.3g}", file=sys.stderr)
    print(f"{out}: tuned study {out / 'tuned.toml'}; hmc-jax report {out}", file=sys.stderr)
    return 0


def _cmd_search_each(args) -> int:
    import json as _json

    from .robust.worst import WORST_FILE, run_each
    for flag, v in (("--requirement", args.requirement), ("--objective", args.objective)):
        if v is not None:
            raise CampaignError(f"--each-requirement and {flag} {v!r}: give one of them "
                                "(--each-requirement searches every requirement's own margin)")
    if args.refine or args.refine_budget is not None:
        raise CampaignError("--each-requirement and --refine: not offered together (refine "
                            "one requirement's worst case: hmc-jax search STUDY --requirement "
                            "NAME --refine)")
    for flag, v in (("--stop-at-failure", args.stop_at_failure),
                    ("--no-baseline", args.no_baseline)):
        if v:
            raise CampaignError(f"--each-requirement and {flag}: not offered together "
                                "(each requirement's search spends its budget; the Monte "
                                "Carlo campaign is the baseline)")
    interrupt.set_message(lambda signum: "finished requirements and stored batches are kept; "
                                         f"the same command resumes: {_command()}",
                          after_progress_bar=not args.quiet)
    out = run_each(args.study, args.out, budget=args.budget, population=args.population,
                   seed=args.seed, progress=not args.quiet)
    res = _json.loads((out / WORST_FILE).read_text())
    for r in res["requirements"]:
        how = ("plant-independent" + (f" ({r['decided_by']['text']})" if r["decided_by"]
                                      else "") if r["plant_independent"] else
               f"search {_margin(r['search']['margin'])}")
        w = r["search"] if r["worst_from"] == "search" else r["monte_carlo"]
        print(f"  {r['requirement']:16s} worst margin {_margin(r['worst_margin'])} "
              f"({'holds' if r['holds'] else 'BROKEN'}; MC {_margin(r['monte_carlo']['margin'])}"
              f", {how}): {w['replay']}", file=sys.stderr)
    print(f"{out}: {res['simulations']} simulations ({res['budget_per_requirement']} per "
          f"requirement searched and for the campaign); hmc-jax report {out}", file=sys.stderr)
    return 0


def _cmd_rare(args) -> int:
    import json as _json

    from .robust.rare import default_out, run_rare
    text, study = _read_study(args.study)
    out = Path(args.out) if args.out is not None else default_out(study, args.method,
                                                                   args.requirement)
    _resumable("subset simulation" if args.method == "subset" else "FORM importance sampling",
               out, args.quiet)
    out = run_rare(args.study, out, target_cov=args.target_cov, per_level=args.per_level,
                   p0=args.p0, budget=args.budget, seed=args.seed, progress=not args.quiet,
                   study=study, text=text, method=args.method, requirement=args.requirement,
                   defensive=args.defensive)
    r = _json.loads((out / "manifest.json").read_text())["rare"]
    print(rare_summary(out, r, args.method), file=sys.stderr)
    return 0


def rare_summary(out, r: dict, method: str) -> str:
    """The terminal's line for a ``rare`` folder ``out`` from its manifest's ``rare``
    part ``r``: a FORM run that did not converge says that β is its last iterate's, and
    an estimate with no failing sample gives its one-sided bound (or says there is none),
    never a blank or "n/a" (issue 30)."""
    p, ci = r["probability"], r["interval"]
    fmt = lambda v: "n/a" if v is None else f"{v:.3g}"  # noqa: E731
    if method == "form":
        from .analysis.robust_report import design_point_text, interval_text
        converged = r["hlrf_stopped"] == "converged"
        how = (design_point_text(converged, r["hlrf_stopped"], r["iterations"], r["beta"],
                                 r["pf_form"], fmt)
               + f"; {r['derivative_evaluations']} flights with derivatives; importance "
               "sampling at the " + ("design point" if converged else "last iterate")
               + (f" (defensive mixture λ = {r['defensive']:g})" if r.get("defensive") else "")
               + ": ")
        src = f"from {r['evaluations']} simulations, {r['failing']} failing"
        spread = interval_text(ci, r.get("one_sided", False), r.get("bound_basis"), fmt)
    else:
        how, src = "", (f"from {len(r['runs'])} subset simulation run(s), "
                        f"{r['evaluations']} simulations, {r['failing']} failing samples")
        spread = f"95 % interval [{fmt(ci[0])}, {fmt(ci[1])}]"
    cov = "undefined with no failing sample" if p == 0 else fmt(r["cov"])
    return (f"{out}: {how}failure probability {fmt(p)} (CoV {cov}, {spread}) {src}"
            + ("" if r["reached_target"] else
               f"; the target CoV {r['target_cov']:g} was NOT reached within the budget"))


def _cmd_margin(args) -> int:
    import json as _json

    from .robust.margin import MARGIN_FILE, run_margin
    interrupt.set_message(lambda signum: "finished scales are kept; the same command "
                                         "resumes", after_progress_bar=not args.quiet)
    out = run_margin(args.study, args.out, scales=args.scales, draws=args.draws,
                     budget=args.budget, population=args.population, seed=args.seed,
                     progress=not args.quiet)
    m = _json.loads((out / MARGIN_FILE).read_text())
    for r in m["scales"]:
        print(f"  scale {r['scale']:<6g} pass rate {r['pass_rate']:.3f} "
              f"[{r['ci_low']:.3f}, {r['ci_high']:.3f}] ({r['mc_draws']} draws)  "
              f"worst margin found {_margin(r['search_worst_margin'])} "
              f"({r['search_worst_requirement']})", file=sys.stderr)
    for r in m.get("per_requirement") or []:
        held = ("fails at every tested scale" if r["holds_up_to_scale"] is None else
                f"holds up to scale {r['holds_up_to_scale']:g}"
                + (f", fails at {r['first_failing_scale']:g}" if r["bounded"] else
                   " (every tested scale)"))
        print(f"  {r['requirement']:16s} {held}; worst margin at the largest scale "
              f"{_margin(r['worst_margin_at_largest_scale'])}", file=sys.stderr)
    print(f"{out}: {m['headline']['text']}", file=sys.stderr)
    return 0


def _cmd_info(args) -> int:
    from . import info
    if args.build_kernel:
        from .lmi import kernel_path
        try:
            k = kernel_path.build(force=True)
        except Exception as exc:  # noqa: BLE001 - a build that cannot start: its reason
            k = {"path": "jax", "reason": f"{type(exc).__name__}: {_one_line(exc)}"}
        print(json.dumps(k, indent=1) if args.json else "\n".join(info.kernel_lines(k)))
        if k.get("path") != "ffi":
            print(f"hmc-jax: error: the CPU kernel was not built: {k.get('reason')}",
                  file=sys.stderr)
            return 1
        return 0
    res = info.gather()
    print(json.dumps(res, indent=1) if args.json else info.text(res))
    return 0


def _cmd_keys(args) -> int:
    from .study import describe
    print(describe(args.plant))
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse with its errors as the one line every other bad input gets (exit 2)."""

    def error(self, message):
        sys.stderr.write(f"hmc-jax: error: {self.prog}: {message} (see {self.prog} --help)\n")
        sys.exit(2)


def main(argv=None) -> int:
    ap = _Parser(prog="hmc-jax", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    r = sub.add_parser("run", help="run one or more study files")
    r.add_argument("studies", nargs="+", help="study TOML file(s)")
    r.add_argument("--out", required=True,
                   help="output folder (several studies: one sub-folder per study name)")
    r.add_argument("--quiet", action="store_true", help="no progress line")
    r.set_defaults(fn=_cmd_run)
    c = sub.add_parser("campaign", help="Monte Carlo campaign of a study's dispersions")
    c.add_argument("study", help="study TOML file with [campaign] and [dispersions]")
    c.add_argument("--out", default=None, help="campaign folder, resumed if it holds this "
                   "campaign (default: runs/<study name>)")
    c.add_argument("--draws", type=int, default=None, help="number of draws (default: the study's)")
    c.add_argument("--chunk", type=int, default=None, help="draws per compiled batch")
    c.add_argument("--seed", type=int, default=None, help="campaign seed (default: the study's)")
    c.add_argument("--trajectories", default="", help="comma-separated draw indices whose "
                   "full trajectories are written")
    c.add_argument("--workers", type=int, default=None, help="run the chunks on a Dask "
                   "LocalCluster of N worker processes (one thread each), started and closed "
                   "by the command")
    c.add_argument("--scheduler", default=None, help="run the chunks on an existing Dask "
                   "cluster: tcp://HOST:PORT or a scheduler file")
    c.add_argument("--compile-cache", default=None, metavar="DIR", help="JAX persistent "
                   "compilation cache folder (new workers and reruns load instead of compiling)")
    c.add_argument("--gradients", action="store_true", help="also the derivative of every "
                   "requirement's margin with respect to every dispersed value, per draw, by "
                   "forward mode through the closed loop (gradients.parquet; "
                   "docs/derivatives.md)")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(fn=_cmd_campaign)
    se = sub.add_parser("search", help="worst case of a study's dispersions (CMA-ES on the "
                        "margin)")
    se.add_argument("study", help="study TOML file with random [dispersions]")
    se.add_argument("--budget", type=int, required=True, help="simulations (whole "
                    "generations of --population); with --each-requirement, per requirement "
                    "searched and for the Monte Carlo campaign")
    se.add_argument("--requirement", default=None, help="minimise this requirement's own "
                    "margin (margin_NAME) instead of the draw margin")
    se.add_argument("--each-requirement", action="store_true", help="a Monte Carlo campaign, "
                    "then one search per requirement the dispersions move, into DIR/<name>; "
                    "DIR/worst-cases.json: the worst case per requirement (default DIR "
                    "runs/<study name>-worst)")
    se.add_argument("--objective", default=None, help="margin (default: the smallest "
                    "requirement margin) or soft (the same sign, ranks by every requirement: "
                    "requirements.soft_margin)")
    se.add_argument("--population", type=int, default=None, help="CMA-ES population = "
                    "engine batch (default: min(campaign.chunk, 32), at least 3)")
    se.add_argument("--seed", type=int, default=None, help="default: the study's campaign seed")
    se.add_argument("--stop-at-failure", action="store_true", help="stop after the first "
                    "generation holding a failure")
    se.add_argument("--no-baseline", action="store_true", help="skip the plain Monte Carlo "
                    "baseline (as many simulations as the search used)")
    se.add_argument("--refine", action="store_true", help="then refine the best point by "
                    "L-BFGS-B on the objective's gradient (flights with derivatives, forward "
                    "mode): refine.parquet, refine.json")
    se.add_argument("--refine-budget", type=int, default=None, help="most flights of the "
                    "refinement (default 20)")
    se.add_argument("--out", default=None, help="folder (default runs/<study name>-search)")
    se.add_argument("--quiet", action="store_true", help="no progress bar")
    se.set_defaults(fn=_cmd_search)
    tu = sub.add_parser("tune", help="tune the controller's parameters for the highest "
                        "probability of meeting every requirement over the dispersion "
                        "(CMA-ES on common draws), validated on fresh draws")
    tu.add_argument("study", help="study TOML file with random [dispersions]")
    tu.add_argument("--params", required=True, help="NAME=LOW:HIGH[:log],... (e.g. "
                    "mpc.r_weight=1:100:log,model.beta.g=1e-4:1e-3); a structural one as "
                    "NAME=V1|V2|... (identifier.window=50|100); hmc_jax.robust.tunable "
                    "lists what may be tuned")
    tu.add_argument("--draws", type=int, required=True, help="common draws every candidate "
                    "flies")
    tu.add_argument("--budget", type=int, required=True, help="flights (whole generations "
                    "of --population x --draws), per value of a structural parameter")
    tu.add_argument("--population", type=int, default=None, help="candidates per "
                    "generation (default 16)")
    tu.add_argument("--objective", default=None, help="failure (default: the failure "
                    "fraction, ties by the mean margin), quantile:Q (the Q-quantile of the "
                    "margin), or worst (the smallest margin)")
    tu.add_argument("--seed", type=int, default=None, help="seed of the common draws and "
                    "of CMA-ES (default: the study's campaign seed)")
    tu.add_argument("--validate-draws", type=int, default=1000, help="fresh draws the best "
                    "and the study's own parameters are each flown on (0: no validation)")
    tu.add_argument("--validate-seed", type=int, default=None, help="their seed (default "
                    "--seed + 1)")
    tu.add_argument("--refine", action="store_true", help="then refine the best by "
                    "L-BFGS-B on the gradient of the objective (quantile:Q or worst), "
                    "forward mode over the common draws: refine.parquet")
    tu.add_argument("--refine-budget", type=int, default=None, help="most evaluations of "
                    "the refinement, each --draws flights with derivatives (default 8)")
    tu.add_argument("--refine-radius", type=float, default=None, help="the refinement "
                    "stays within this fraction of each parameter's unit range of the best "
                    "(default 0.05)")
    tu.add_argument("--out", default=None, help="folder (default runs/<study name>-tune)")
    tu.add_argument("--quiet", action="store_true", help="no progress bar")
    tu.set_defaults(fn=_cmd_tune)
    ra = sub.add_parser("rare", help="failure probability by subset simulation, or by FORM "
                        "and importance sampling")
    ra.add_argument("study", help="study TOML file with random [dispersions]")
    ra.add_argument("--method", choices=("subset", "form"), default="subset",
                    help="subset: subset simulation (default); form: the design point by "
                    "improved HL-RF on the margin's derivatives, then importance sampling "
                    "there")
    ra.add_argument("--requirement", default=None, help="the limit state is this "
                    "requirement's own margin (margin_NAME) instead of the draw margin")
    ra.add_argument("--target-cov", type=float, default=0.2, help="independent runs are "
                    "pooled until the estimate's coefficient of variation is at most this "
                    "(default 0.2)")
    ra.add_argument("--per-level", type=int, default=None, help="samples per level N "
                    "(default 500); with --method form, the importance sampling batch "
                    "(flights per engine batch, default 100)")
    ra.add_argument("--p0", type=float, default=None, help="conditional probability of a "
                    "level (default 0.1; not with --method form)")
    ra.add_argument("--budget", type=int, default=None, help="most simulations (default "
                    "100000; with --method form, of importance sampling)")
    ra.add_argument("--defensive", type=float, default=None, help="with --method form: "
                    "the share of the importance sampling draws taken from the nominal "
                    "density (a defensive mixture, weights at most 1/share: still unbiased "
                    "when the design point misses another failure region; default 0)")
    ra.add_argument("--seed", type=int, default=None, help="default: the study's campaign seed")
    ra.add_argument("--out", default=None, help="folder (default runs/<study name>-rare, "
                    "-rare-form with --method form, then -<requirement> with --requirement)")
    ra.add_argument("--quiet", action="store_true", help="no progress bar")
    ra.set_defaults(fn=_cmd_rare)
    mg = sub.add_parser("margin", help="pass rate and worst margin against a scale of the "
                        "dispersions: the robustness margin")
    mg.add_argument("study", help="study TOML file with random [dispersions]")
    mg.add_argument("--scales", default="1,1.5,2,3,4", help="increasing positive scales "
                    "(default 1,1.5,2,3,4)")
    mg.add_argument("--draws", type=int, default=None, help="Monte Carlo draws per scale "
                    "(default 200)")
    mg.add_argument("--budget", type=int, default=None, help="search simulations per scale "
                    "(default 256)")
    mg.add_argument("--population", type=int, default=None, help="CMA-ES population")
    mg.add_argument("--seed", type=int, default=None, help="default: the study's campaign seed")
    mg.add_argument("--out", default=None, help="folder (default runs/<study name>-margin)")
    mg.add_argument("--quiet", action="store_true", help="no progress bars")
    mg.set_defaults(fn=_cmd_margin)
    rp = sub.add_parser("replay", help="rerun one draw of a campaign from its folder")
    rp.add_argument("dir", help="campaign folder (from hmc-jax campaign)")
    rp.add_argument("--draw", type=int, required=True, help="draw index")
    rp.add_argument("--out", default=None, help="output folder (default DIR/replay/draw-I)")
    rp.add_argument("--alone", action="store_true", help="run as a batch of one (faster; "
                    "agrees to about 1e-5 rad instead of reproducing the row exactly)")
    rp.set_defaults(fn=_cmd_replay)
    rr = sub.add_parser("report", help="HTML + Markdown + JSON robustness report of a campaign")
    rr.add_argument("dir", help="campaign folder (from hmc-jax campaign)")
    rr.add_argument("--out", default=None, help="report folder (default DIR/report)")
    rr.set_defaults(fn=_cmd_report)
    cp = sub.add_parser("compare", help="two campaigns' statistics side by side, with tests")
    cp.add_argument("dir_a", help="campaign folder A")
    cp.add_argument("dir_b", help="campaign folder B")
    cp.add_argument("--out", default=None, help="output folder (default DIR_B/compare)")
    cp.set_defaults(fn=_cmd_compare)
    k = sub.add_parser("keys", help="list every study key with its default and meaning")
    k.add_argument("--plant", default=None,
                   help="the keys of this plant's studies ([sim] plant: nonlinear, "
                        "characteristic, winged_cone, an entry point of group "
                        "hmc_jax.plants, or package.module:attribute)")
    k.set_defaults(fn=_cmd_keys)
    inf = sub.add_parser("info", help="versions, devices, CPU, the LMI kernel's state and "
                         "the compilation cache of this installation")
    inf.add_argument("--json", action="store_true", help="print it as JSON")
    inf.add_argument("--build-kernel", action="store_true", help="build the C++ LMI kernel "
                     "now (again after a failed build) and print its state: exit 0 when "
                     "it is built, 1 with the reason when not")
    inf.set_defaults(fn=_cmd_info)
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a bad argument (2, its line already printed)
        return int(exc.code or 0)
    interrupt.set_message(lambda signum: "nothing half-written was left")
    try:
        with interrupt.handling():
            return args.fn(args)
    except HmcError as exc:
        print(f"hmc-jax: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except CampaignIncomplete as exc:
        print(f"hmc-jax: error: {_one_line(exc)}", file=sys.stderr)
        return 1
    except OSError as exc:  # a full disk, a read error, a folder removed underneath
        where = " ".join(repr(str(f)) for f in (exc.filename, exc.filename2) if f)
        print(f"hmc-jax: error: {where + ': ' if where else ''}{exc.strerror or exc} "
              "(nothing half-written was left; a campaign folder stays resumable)",
              file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: BLE001 - a bug: one line, the traceback on request
        if os.environ.get("HMC_JAX_TRACEBACK"):
            traceback.print_exc()
        print(f"hmc-jax: internal error: {type(exc).__name__}: {_one_line(exc)} (a bug; "
              "HMC_JAX_TRACEBACK=1 prints the traceback)", file=sys.stderr)
        return 1


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


if __name__ == "__main__":
    sys.exit(main())
