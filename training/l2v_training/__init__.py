"""Laser2Vec training: readers, the contract bitmap, VAE, similarity MLP, export, evaluation.

Stable APIs used by the extension's parity tests (see training/README.md):

* ``l2v_training.bitmap.rasterize(ranges, angle_min, angle_increment, range_max, first=None, last=None)``
* ``l2v_training.bitmap.bitmap_sha256(bitmap)``
* ``l2v_training.data.read_log(path, limit=None)`` -> ``Log`` (also ``read_carmen``, ``read_fullrate``)
"""
__all__ = ["bitmap", "data"]
