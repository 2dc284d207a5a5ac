"""models: the vehicle's physics and the controller's estimators, as pure JAX functions.

The 6-state attitude plant with the paper's coefficient ranges, the per-channel
second-order characteristic model, the gray (1-AGO) least-squares identifier, the
feedforward compensation of the lumped disturbance and the measurement noise; no I/O.

Stage 2 of the pipeline study → models → lmi → loops → campaign → analysis → robust →
cli. Imports only ``errors`` and ``enums``; never another stage (``study`` reads its two
constant tables, ``channels`` and ``params``, to validate a study file).
"""
