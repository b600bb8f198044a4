from sb3_crowdswitch.awac.awac import AWAC
from sb3_crowdswitch.awac.policies import AWACPolicy, MlpPolicy, MultiInputPolicy

__all__ = ["AWAC", "AWACPolicy", "MlpPolicy", "MultiInputPolicy"]
