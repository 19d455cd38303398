"""The spectral diffusion prior: a DiT denoiser of absolute functional maps |C| (30x30)."""
