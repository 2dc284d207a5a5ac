"""campaign: Monte Carlo campaigns of thousands of draws, resumable, on one process or Dask.

Samples the draws (``sampling``, ``draws``), plans them as chunk tasks (``plan``), runs
each chunk through the batched engine (``chunks``, ``records``) in this process or on
Dask workers (``executors``) and writes the folder by its protocol (``folder``, ``run``).

Stage 5 of study → models → lmi → loops → campaign → analysis → robust → cli. Imports
``study``, ``models``, ``loops`` (and ``errors``, ``enums``, ``files``, ``interrupt``);
never ``analysis``, ``robust`` or ``cli``.
"""
