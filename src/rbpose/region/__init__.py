"""The region-based measurement (docs/algorithm.md §15): a sparse viewpoint model of each object's silhouette
contour, rendered once from its mesh, and a refiner that aligns that contour with the image along
correspondence lines, by Newton steps on foreground/background colour statistics learned from the image.

Pure numpy (the viewpoint model's build needs the renderer); no I/O outside the model cache.
"""
