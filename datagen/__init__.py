"""datagen: annotated parts -> pybullet bin piles -> exactly labelled depth datasets.

Modules: ``config`` (YAML -> DatasetConfig), ``scene`` (bin boxes, poses, cameras),
``decompose`` (hole-keeping convex decomposition, cached), ``physics`` (pybullet Sim,
part bodies, settling, pile faults), ``render`` / ``sensor`` / ``coco`` / ``preview``
(labels, sensor model, COCO records, overlays), ``pipeline`` (scenes, shards, resume,
merge), ``io`` (``load_frame``), ``audit``, ``cli`` (``funcbin dataset``).
Nothing heavy is imported here. See docs/datagen.md.
"""
