"""Scoring: the benchmarks' metrics computed as their devkits do (``metrics``), evaluation of a
model or saved maps on a dataset (``evaluate``), the risk map as a confidence: sparsification and
the calibration fits (``confidence``), fitting a network's calibrations on held-out scenes
(``calibrate``), the ``eval`` run (``run``), and benchmark submissions and their validation
(``kitti``; ``middlebury_eth3d``; ``submit`` and ``leaderboard`` are their deprecated paths).

May import every layer below it: ``stereorisk.infer``, ``camera``, ``pairs``, ``train``,
``runtime``, ``nn``, ``data`` and the basics. Never export or cli.
"""
