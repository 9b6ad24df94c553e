"""The networks and the risk head (PyTorch): the L1-risk layer (``risk``), the building blocks
(``layers``, ``features``, ``volume``, ``aggregation``), the Stereo Risk cascade (``model``), the
published cost-volume networks (``gwcnet``, ``acvnet``), the config -> network table
(``networks``), stereorisk checkpoints (``checkpoint``) and published ones (``official``).

May import: the basics (``stereorisk.config``, ``io``, ``errors``, ``modelfile``, ``limits``) and
torch. Never the data, training, runtime, evaluation or camera layers.
"""
