"""Training: the loop and its data pipeline (``loop``), recipes (``recipes``), augmentation
(``augment``), the loss (``loss``), validation (``validation``), torchrun helpers
(``distributed``), the measured dry run (``dryrun``), how a run meets SIGINT / SIGTERM
(``signals``) and the autocast precision, with a probe of this CPU's bf16 backward (``precision``).

May import: ``stereorisk.runtime`` (validation scores with the same Predictor as eval),
``stereorisk.nn``, ``stereorisk.data`` and the basics. Never evaluation, camera, export or cli.
"""
