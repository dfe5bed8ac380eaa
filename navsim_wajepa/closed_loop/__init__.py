"""Closed-loop evaluation beyond NAVSIM. ``hugsim_stats``: HUGSIM's per-episode ``eval.json`` files
aggregated into NC, DAC, TTC, COM, PDMS, RC and HD-Score per source dataset, per difficulty level and
overall under the paper's three aggregation rules (``wajepa hugsim-stats``). Pure Python: nothing here
imports HUGSIM.
``controller``: HUGSIM's ego controller (its plan -> iLQR -> kinematic bicycle step) in numpy, for a CPU
closed-loop simulator."""
