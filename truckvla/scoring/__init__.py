"""Truck-PDMS: a trailer-aware, NAVSIM-style planning score of planned trajectories in the logged scene
(scene.py: the scene; tracker.py: the non-reactive simulation; planning_score.py: the sub-scores)."""
