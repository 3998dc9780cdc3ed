"""Fitting: the ARKit-52 face rig, personalization, ICP + blendshape solve, the labeller."""
