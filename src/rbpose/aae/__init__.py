"""rbpose.aae: the Augmented Auto-Encoder, its training, the rotation codebook and model folders.

Modules (importing this package imports nothing heavy; ``codebook`` is numpy-only for the filter process):

- ``model``: encoder / decoder networks (``fast`` / ``full`` profiles), ``select_device``, inference
  ``Encoder`` and ``load_encoder(folder)``.
- ``codebook``: ``RotationCodebook`` (numpy only) and ``ModelFolderError``.
- ``so3_grid``: the near-uniform rotation grid (Fibonacci viewing directions × in-plane angles), neighbours.
- ``views``: codebook view geometry, rendering, the in-plane warp, the training-view cache.
- ``augment`` / ``loss`` / ``train``: training (``rbpose train``).
- ``codebook_build``: rendering + encoding a codebook (``rbpose codebook``).
- ``model_folder``: ``load_model(folder)`` (encoder + codebook, checked together), ``save_model_folder``.
- ``report``: retrieval / depth-cue / throughput report (``rbpose model report``).
- ``target_object``: the object a model is trained for (registry name or mesh file).
"""
