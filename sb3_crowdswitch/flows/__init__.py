"""Graph normalizing flow (GATv2 affine couplings) and the switching administrator built on it."""

from sb3_crowdswitch.flows.administrator import SETTINGS, FlowAdministrator
from sb3_crowdswitch.flows.coupling import GATv2AffineCoupling, GATv2Conditioner
from sb3_crowdswitch.flows.data import FEATURE_MAPS, HUMAN_FEATURES, node_features
from sb3_crowdswitch.flows.ensemble import FlowEnsemble, load_administrator, make_administrator
from sb3_crowdswitch.flows.flow import GraphFlow, block_masks
from sb3_crowdswitch.flows.graph import crowd_graph

__all__ = [
    "FEATURE_MAPS",
    "HUMAN_FEATURES",
    "SETTINGS",
    "FlowAdministrator",
    "FlowEnsemble",
    "GATv2AffineCoupling",
    "GATv2Conditioner",
    "GraphFlow",
    "block_masks",
    "crowd_graph",
    "load_administrator",
    "make_administrator",
    "node_features",
]
