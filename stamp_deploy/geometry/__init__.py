"""Geometry shared by the world, the models, the runtime and the evaluation.

``pose`` and ``boxes`` are numpy-only (the torch-free runtime imports them);
``warp`` is the torch implementation of feature warping, ``grid`` its numpy twin
for the runtime.
"""
