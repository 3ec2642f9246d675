"""Geometry shared by the simulator and the engine: SE(3) / SE(2) transforms (:mod:`.transforms`) and motion
profiles (:mod:`.motion`). A leaf: it imports numpy and scipy only, nothing of the project."""
