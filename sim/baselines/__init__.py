"""Baselines the GBP swarm is compared with, run in the same world by the same kind of runner.

- `hybrid_pso`: the Hybrid PSO of Ebert, Berlinger, Haghighat and Nagpal (IROS 2022).
"""

from .hybrid_pso import HybridPSOParams, HybridPSOSwarm, run_hybrid_pso

__all__ = ["HybridPSOParams", "HybridPSOSwarm", "run_hybrid_pso"]
