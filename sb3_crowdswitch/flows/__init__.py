"""Graph normalizing flow (GATv2 affine couplings) and the switching administrator built on it."""

from sb3_crowdswitch.flows.administrator import SETTINGS, FlowAdministrator, administrator_config
from sb3_crowdswitch.flows.config import AdministratorConfig, DecisionConfig, NetworkConfig, TrainingConfig
from sb3_crowdswitch.flows.coupling import GATv2AffineCoupling, GATv2Conditioner
from sb3_crowdswitch.flows.data import FEATURE_MAPS, HUMAN_FEATURES, node_features
from sb3_crowdswitch.flows.ensemble import FlowEnsemble, load_administrator, make_administrator
from sb3_crowdswitch.flows.flow import GraphFlow, block_masks
from sb3_crowdswitch.flows.graph import crowd_graph
from sb3_crowdswitch.flows.scores import NORMALIZATIONS, SCORE_MODES, normalization, score_mode

__all__ = [
    "FEATURE_MAPS",
    "HUMAN_FEATURES",
    "NORMALIZATIONS",
    "SCORE_MODES",
    "SETTINGS",
    "AdministratorConfig",
    "DecisionConfig",
    "FlowAdministrator",
    "FlowEnsemble",
    "GATv2AffineCoupling",
    "GATv2Conditioner",
    "GraphFlow",
    "NetworkConfig",
    "TrainingConfig",
    "administrator_config",
    "block_masks",
    "crowd_graph",
    "load_administrator",
    "make_administrator",
    "node_features",
    "normalization",
    "score_mode",
]
