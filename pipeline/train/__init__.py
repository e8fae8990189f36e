"""Training loops (stage 1: 3DGS + Gaussian Feature Field). Import the stage modules directly, e.g.
`from pipeline.train.stage1 import train_stage1` (kept lazy so importing the package stays cheap)."""
