"""Scene models: the Gaussian parameter set (`gaussians`), the Gaussian Feature Field (`field`), the codebook
attention decoders (`attention`), and loading trained stores back into them (`trained`)."""
