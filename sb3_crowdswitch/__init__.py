from sb3_crowdswitch.awac import AWAC
from sb3_crowdswitch.extractors import RelationalGraphExtractor

__all__ = ["AWAC", "RelationalGraphExtractor"]
