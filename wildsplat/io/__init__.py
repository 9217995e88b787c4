"""File formats: COLMAP sparse models, PLY clouds, transforms.json, reference poses."""
