"""The plumbing every room shares: errors, strict params, scene paths, the stage context, atomic schema-checked
Zarr stores, resumable item checkpoints, progress, and picture helpers."""
