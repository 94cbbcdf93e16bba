"""Studies: workflows that run the estimator over many scenes and measure it.

The benchmark, the BOP runner and its Ray pool, the calibration fit, ablations, training-data
generation, the hypothesis recall study, the OpenCV PPF comparison and the grasp trials. They sit
above every stage (they may import any of them) and below the commands.
"""
