"""Matching local features between images.

MATCHERS is the registry of matchers (the style of `supergf.plugins`): each name maps to the
factory `(name, *, ratio, weights, device, precision) -> PairMatcher` in `matching/match.py`, imported only
when that matcher is built (`match.make_matcher`), so listing the matchers imports no torch.
"""

MATCHERS = {
    "nn-mutual": "supergf.matching.match:nn_matcher",
    "nn-ratio": "supergf.matching.match:nn_matcher",
    "lightglue": "supergf.matching.match:glue_matcher",
    "lighterglue": "supergf.matching.match:glue_matcher",
}
NETWORK_MATCHERS = ("lightglue", "lighterglue")  # the matchers that run in the `precision` setting's precision

__all__ = ["MATCHERS", "NETWORK_MATCHERS"]
