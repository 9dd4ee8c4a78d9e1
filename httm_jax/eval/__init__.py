"""Evaluation: datasets.py (7-Scenes / NRGBD), scannet.py (ScanNet long sequences), protocol.py (FastVGGT's
reconstruction metric), poses.py (camera-pose metrics through evo), evaluation.py (`httm-vggt eval`: Sim(3)
alignment and metrics), runner.py (`httm-vggt eval-dataset`: the paper's tables, resumable), study.py (merge
settings against dense)."""
