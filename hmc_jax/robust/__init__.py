"""Where does the controller fail? Worst-case search, rare-event probabilities and the
robustness margin (docs/rare-events.md).

- :mod:`.cmaes` — CMA-ES (the ``cma`` package) over a box, one generation per batch;
- :mod:`.subset` — subset simulation (Au & Beck 2001) in standard normal space, one
  batch per Markov-chain step; :mod:`.lockstep` — several independent runs of it
  advanced together, their points grouped into full batches;
- :mod:`.space` — a study's dispersion space as search coordinates and as standard
  normal coordinates, and the scaled study of ``[dispersions] scale``;
- :mod:`.evaluate` — points of those spaces → table rows through the batched engine;
  :mod:`.derivatives` — the same with a limit state's gradient (forward mode);
- :mod:`.form` — FORM (improved HL-RF) and importance sampling at the design point;
- :mod:`.search`, :mod:`.rare`, :mod:`.margin` — the ``hmc-jax search``, ``rare`` and
  ``margin`` commands; :mod:`.rare_form` — ``rare --method form``; :mod:`.refine` —
  ``search --refine``; :mod:`.worst` — ``search --each-requirement``, the worst case
  of every requirement; :mod:`.output` — their resumable folders.

Stage 7 of study → models → lmi → loops → campaign → analysis → robust → cli. Imports
``study``, ``loops``, ``campaign``, ``analysis`` (and ``errors``, ``files``); never
``cli``.
"""
