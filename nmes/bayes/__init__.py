"""Learning from every run: per-patient, safe Bayesian optimisation of the RISE gains.

:func:`propose` returns the next gain set of one patient for one reference from the patient's
controlled runs (:class:`RunObservation`), with the session's model as the prior
(:func:`model_prior`) and, for a cold start, the clinic's other patients of the same condition.
See docs/bayes.md.
"""

from nmes.bayes.optimiser import (
    PROPOSAL_OVER_MODEL_P,
    Assessment,
    ModelPrior,
    PriorFn,
    Proposal,
    RunObservation,
    SafetySettings,
    expected_improvement,
    in_trust_region,
    proposal_preferred,
    propose,
    scale,
    unscale,
)
from nmes.bayes.prior import model_prior, observation, run_fractions

__all__ = [
    "PROPOSAL_OVER_MODEL_P",
    "Assessment",
    "ModelPrior",
    "PriorFn",
    "Proposal",
    "RunObservation",
    "SafetySettings",
    "expected_improvement",
    "in_trust_region",
    "model_prior",
    "observation",
    "proposal_preferred",
    "propose",
    "run_fractions",
    "scale",
    "unscale",
]
