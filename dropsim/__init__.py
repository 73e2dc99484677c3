"""dropsim: water drops and flows on glass panes, in JAX.

After Chen, Chen & Wong, "A heuristic approach to the simulation of water drops and
flows on glass panes", Computers & Graphics 37 (2013). Units: SI, with lengths on
the pane in cells of ``SimConfig.cell_size`` metres (see ``dropsim.types``).
"""

from dropsim.state import add_drops, init, live_count, total_mass
from dropsim.pipeline import rollout, step
from dropsim.types import Ledger, Params, Particles, SimConfig, State, Stats

__version__ = "0.1.0"

__all__ = ["SimConfig", "Params", "State", "Particles", "Ledger", "Stats", "init",
           "step", "rollout", "add_drops", "total_mass", "live_count"]
