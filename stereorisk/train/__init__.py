"""Training: the loop and its data pipeline (``loop``), recipes (``recipes``), augmentation
(``augment``), the loss (``loss``), validation (``validation``), torchrun helpers
(``distributed``), the measured dry run (``dryrun``) and how a run meets SIGINT / SIGTERM
(``signals``).

May import: ``stereorisk.runtime`` (validation scores with the same Predictor as eval),
``stereorisk.nn``, ``stereorisk.data`` and the basics. Never evaluation, camera, export or cli.
"""
