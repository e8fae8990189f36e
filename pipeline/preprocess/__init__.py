"""Preprocessing: masks per view (`segmentation`), a language feature per mask (`embedding`, `encoders/`), their
packing (`maskpack`), the PCA to the low-dimensional space (`pca`) and the codebook (`codebook`)."""
