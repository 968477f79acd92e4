"""Data for coteach: file formats, dataset readers and synthetic generators (uint8 images, float flow)."""
