from sb3_crowdswitch.awac import AWAC
from sb3_crowdswitch.extractors import RelationalGraphExtractor
from sb3_crowdswitch.flows import FlowAdministrator
from sb3_crowdswitch.shield import RandomSwitch, SwitchingPolicy, SwitchingShield

__all__ = [
    "AWAC",
    "FlowAdministrator",
    "RandomSwitch",
    "RelationalGraphExtractor",
    "SwitchingPolicy",
    "SwitchingShield",
]
