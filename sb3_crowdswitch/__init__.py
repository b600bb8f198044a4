from sb3_crowdswitch.awac import AWAC
from sb3_crowdswitch.extractors import RelationalGraphExtractor
from sb3_crowdswitch.flows import FlowAdministrator, FlowEnsemble
from sb3_crowdswitch.shield import RandomSwitch, SwitchingPolicy, SwitchingShield
from sb3_crowdswitch.switch_settings import switch_setting

__all__ = [
    "AWAC",
    "FlowAdministrator",
    "FlowEnsemble",
    "RandomSwitch",
    "RelationalGraphExtractor",
    "SwitchingPolicy",
    "SwitchingShield",
    "switch_setting",
]
