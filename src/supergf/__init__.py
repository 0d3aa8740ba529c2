"""SuperGF: one local-feature network gives both matching features and a global descriptor.

`supergf.Localizer` (loaded on first use) localizes new images one at a time against a map.
"""

import os

# OpenMP threads that spin while they wait for each other stall whenever another job shares the
# cores: one LighterGlue pair on 2 threads took 7.4-8.0 s with the default policy and 0.31-0.74 s
# with PASSIVE, on 2 cores under a load average of 8-9. OpenMP reads the policy
# when torch loads it, so this holds where supergf is imported before torch (its CLI, its
# benchmarks); a value the user set wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"


def __getattr__(name: str):
    if name == "Localizer":
        from supergf.pipeline.localizer import Localizer

        return Localizer
    raise AttributeError(f"module 'supergf' has no attribute {name!r}")
