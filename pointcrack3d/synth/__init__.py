"""Helpers of :mod:`pointcrack3d.synthetic`: height fields of cracked rock, a ray-cast scanner."""
