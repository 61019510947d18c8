"""Simulated models of the ``drivers`` interfaces: procedural scenes with ground truth,
sensor models, camera paths, fault injection, device emulators and a mock arm.

The simulator is the project's ground truth. Ground truth never flows through a
frame: the evaluation harness reads it from the simulator beside the pipeline's output.
"""
