"""Real-data importers: recorded drives -> in-memory ``ScenarioSet`` (FORMAT.md).

- ``av2.import_av2(sources)``: Argoverse 2 motion-forecasting scenarios and sensor logs.
- ``scenarionet.import_scenarionet(sources)``: ScenarioNet unified pickles (nuScenes, ...),
  loaded with ``scenarionet.restricted_load`` (numpy arrays and builtin containers only).

Both return ``(scenario_set, rejections)``, one ``"PATH: reason"`` per source that could
not be imported; ``common.SourceError`` is the error a bad source raises. Write the set
with ``r2lpl.sim.format.write_scenario_set``.
"""

from r2lpl.sim.importers import av2, common, scenarionet
from r2lpl.sim.importers.av2 import import_av2
from r2lpl.sim.importers.common import SourceError
from r2lpl.sim.importers.scenarionet import RefusedGlobalError, import_scenarionet, restricted_load

__all__ = ["av2", "common", "scenarionet", "import_av2", "import_scenarionet", "restricted_load",
           "SourceError", "RefusedGlobalError"]
