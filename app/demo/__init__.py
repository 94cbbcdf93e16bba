"""The scan-to-grasp demo: stages and the run folder report (driven by run_demo.py)."""
