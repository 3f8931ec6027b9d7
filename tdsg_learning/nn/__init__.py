"""Networks and losses: MLPs and heads (`nets`), loss helpers (`losses`), ψ (`td_repr`), the VAE (`vae`)."""
