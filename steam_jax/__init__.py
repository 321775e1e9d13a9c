"""steam_jax: test-time congestion-aware decentralized MAPF (STEAM) in JAX."""

__version__ = "0.1.0"
