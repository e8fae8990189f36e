"""Scoring: the benchmark metrics (LERF-OVS 2D as LangSplat `lerf2d`, LERF-OVS 3D as OpenGaussian `lerf3d`,
ScanNet-style points `points`, their class lists `classes`), the metrics stage's report (`report`: JSON, CSV,
pictures), and the analysis tools (`study`: ablation tables, `codebook_viz`: what the codebook entries attend to)."""
