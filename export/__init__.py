"""Exporters (ONNX, TorchScript, torch.export) for trained Stereo Risk checkpoints.

Installed as ``stereorisk.export``. The exporters themselves arrive with the export issue.
"""
