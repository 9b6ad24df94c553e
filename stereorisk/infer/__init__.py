"""Running a model over a user's pairs: the request and its checks (``request``: what ``stereorisk
infer`` was asked, refused before any work), one pair's steps (``processing``: rectify, swap,
scale, predict, sparsify), the formats and writers (``outputs``), the overlapped run loop
(``loop``), the job run locally or on Ray Data (``run``; ``ray/``: store, job, manifest, actor,
driver, one module each), what it did (``report``), a bag run's results as a bag (``bagout``) and a run as a Rerun
recording (``viewer``).

May import: ``stereorisk.camera`` (calibration, rigs, doctor's checks), ``runtime``, ``pairs``
and the basics. Never evaluation, train, export or cli. Inside it, top to bottom (the
contract in pyproject.toml): ``run`` > ``report`` > ``request`` > ``ray`` > ``processing`` >
``bagout`` | ``viewer`` | ``loop`` | ``outputs``.
"""
