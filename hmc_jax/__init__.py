"""hmc_jax: Monte Carlo robustness analysis of characteristic-model-based robust MPC
for hypersonic reentry vehicles (Zhang, Sun & Pan 2017; docs/paper-reading.md).

Sub-packages, in the order data flows through them: study → models → lmi → loops →
campaign → analysis → robust → cli. Each imports only stages before it (plus
``errors``, ``enums``, ``files``, ``interrupt``, ``safe``, ``programs``), with one exception: ``study`` reads the
names of ``models.channels`` and the paper's constant tables of ``vehicles`` it validates
against, and
``models`` and ``lmi`` import no stage. Each package's docstring says what it may import;
tests/test_layers.py checks it and this map against the tree.

- ``study``        a study file (TOML) → validated, immutable configuration
    ``study/_schema``  the declarative validator (keys, types, bounds, messages)
    ``study/dispersion``  the ``[dispersions.NAME]`` schema, which NAMEs are dispersed
    ``study/requirements``  the requirement table of a study (declared with its vehicle)
    ``study/vehicle_study``  the study schema of a vehicle other than the paper's
- ``vehicles``     beside the pipeline (issue 32): the plant interface and the airframes;
                   ``study`` resolves ``[sim] plant`` here, later stages read channels
                   and signals from it; imports ``models`` only
    ``vehicles/base`` Vehicle, Channel, Signal, Input, Coefficient · ``vehicles/requirement``
    one requirement row · ``vehicles/reentry_plant`` the paper's 6-state attitude
    dynamics · ``vehicles/reentry_params`` its coefficients and the paper's ranges ·
    ``vehicles/reentry_channels`` its channel layout and true characteristic models ·
    ``vehicles/generic`` the rows, metric columns and ``[params]``
    adapters a vehicle gets by default · ``vehicles/registry`` name, entry point or
    import path → a checked Vehicle · ``vehicles/reentry`` the paper's vehicle
    (nonlinear, characteristic) · ``vehicles/winged_cone`` NASA's winged-cone, with
    ``vehicles/winged_cone_fits`` its curve fits, trim and linearisation
- ``models``       the physics and the estimators, pure JAX
    ``channels`` the names of θ · ``charmodel`` second-order characteristic model and
    its ZOH discretisation ·
    ``tracking`` integral-augmented tracking model · ``compensation`` feedforward of
    the lumped disturbance · ``gray_id`` (with ``_lstsq``) 1-AGO least squares ·
    ``noise`` measurement noise streams · ``units``
- ``lmi``          the mixed H2/H∞ LMI MPC step, certified: cvxpy + Clarabel reference
                   and the jittable JAX interior-point backend (public surface in
                   ``lmi/__init__``; ``lmi.pieces`` for benchmarks)
    ``_blocks`` the LMI matrices (one definition) · ``_validate`` inputs · ``_scaling``
    · ``_api`` ``robust_gain`` · ``_cvxpy`` the reference (DPP) · ``_result`` statuses
    and certificates · ``_jax_problem``, ``_jax_basis`` (the affine basis in closed
    form), ``_jax_linalg``, ``_jax_ipm``, ``_jax_batch``, ``_jax_api`` the JAX interior
    point · ``_jax_track`` path following across steps · ``_jax_implicit`` the
    steps' derivative by the implicit function theorem · ``_kernel`` the C++ CPU
    kernel of both iterations through ``jax.ffi`` (built on first use; ``_kernel._builder``
    its target, cache key and safe build, ``_kernel._watchdog`` the compiler's
    timeout and process group) ·
    ``kernel_path`` which of the two paths (kernel or pure JAX) a configuration runs
- ``loops``        the two closed loops and what they share
    ``settings`` study → radian settings of both loops · ``controller`` one channel's
    step (reference) · ``reference`` the single-run loop (Python, cvxpy) ·
    ``engine`` the batched loop (``lax.scan`` over time, ``vmap`` over draws) ·
    ``trajectory`` the per-step table both loops write
- ``campaign``     Monte Carlo campaigns
    ``sampling`` unit-cube designs (mc, lhs, sobol, saltelli) · ``draws`` the draw
    table and the engine's batched inputs · ``folder`` the folder protocol ·
    ``chunks`` a chunk (or one draw) through the engine · ``records`` outcome → rows ·
    ``plan`` the campaign as chunk tasks (pure, run anywhere) · ``executors``
    in-process or Dask workers · ``run`` the ``hmc-jax campaign`` driver ·
    ``gradients`` per-draw derivatives of every margin (forward mode, ``--gradients``)
- ``analysis``     what is read back
    ``metrics`` single-run metrics · ``statistics`` campaign statistics and intervals ·
    ``report`` HTML/Markdown/JSON report · ``regions`` where each requirement fails
    (a depth-2 tree) · ``compare`` two campaigns · ``replay`` one draw rerun ·
    ``plots`` single-run figures · ``tables`` · ``robust_report`` the figures of the
    margin, the search, subset simulation and the margin against scale ·
    ``local_sensitivity`` a ``--gradients`` campaign's normalised derivatives beside PRCC ·
    ``tune_report`` the report of a tune folder (and its file names)
- ``robust``       where does it fail (docs/rare-events.md)
    ``space`` the dispersion space as search and standard normal coordinates ·
    ``evaluate`` points → rows through the engine · ``cmaes`` CMA-ES over a box ·
    ``subset`` subset simulation · ``lockstep`` its independent runs in full batches ·
    ``search``, ``rare``, ``margin`` the commands ·
    ``worst`` the worst case of every requirement · ``output`` their resumable folders ·
    ``form`` HL-RF and importance sampling · ``derivatives`` margin gradients in the
    search and normal coordinates · ``rare_form`` ``rare --method form`` ·
    ``refine`` ``search --refine`` (L-BFGS-B) · ``tunable`` the controller's tunable
    parameters · ``tune`` ``hmc-jax tune`` (CMA-ES on common draws, the verdict) ·
    ``tune_refine`` ``tune --refine`` (L-BFGS-B on the quantile's forward-mode gradient)
- ``runner``, ``cli``  the ``hmc-jax run`` writer and the command line on top;
  ``info`` what ``hmc-jax info`` says (versions, devices, the LMI kernel) and ``machine``
  the CPU's model and widest vector instruction set
- ``errors`` every exception · ``enums`` statuses as data under jit · ``files``
  atomic writes · ``interrupt`` Ctrl-C and SIGTERM · ``safe`` square roots,
  norms and divisions with finite derivatives where a mask drops them · ``programs``
  the compiled programs a process holds, released before its memory mappings run out
"""
__version__ = "0.1.0"

import jax as _jax

# The gray identifier accumulates sums over the window (1-AGO) and the LMI layer works
# with weights spanning six orders of magnitude: float32 loses both. Enabled at import
# because every numeric path of the package assumes it.
_jax.config.update("jax_enable_x64", True)
