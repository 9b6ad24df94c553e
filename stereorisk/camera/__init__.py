"""The camera side: calibration files, depth and point clouds (``calibration``), rig files and
rectification (``rig``), the board views a calibration is made from (``views``) and the checks on
a user's pair (``doctor``). Running a model on pairs is :mod:`stereorisk.infer`, one layer up
(``infer``, ``processing``, ``video`` and ``cluster`` here are deprecated paths to it).

May import: ``stereorisk.runtime``, ``stereorisk.pairs`` and the basics. Never infer, evaluation,
train, export or cli.
"""
