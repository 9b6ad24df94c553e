"""The camera side: running a model on a user's pairs, folders, globs and videos (``infer``,
``video``), calibration files, depth and point clouds (``calibration``), calibrating a rig from
board views (``rig``) and the checks on a user's pair (``doctor``).

May import: ``stereorisk.runtime`` and the basics (and ``nn``/``data`` through the runtime's
Predictor only). Never evaluation, train, export or cli.
"""
