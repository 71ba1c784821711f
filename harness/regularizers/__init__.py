"""Regularizers (registry ``REGULARIZERS``): l2, weight_decay, dropout, layer_norm,
spectral_norm, augmentation, reset.

Each is a :class:`~harness.regularizers.base.Regularizer` with a config model and the set of
critics it ``applies_to``; an agent composes a list of them through a
:class:`~harness.regularizers.base.RegularizerStack` (hook order in that module's docstring).
"""

from harness.regularizers.augmentation import (
    AugmentationConfig,
    AugmentationRegularizer,
    RunningMoments,
)
from harness.regularizers.base import (
    ALL_CRITICS,
    FLAT_CRITICS,
    Regularizer,
    RegularizerStack,
    build_regularizers,
    check_regularizers,
)
from harness.regularizers.dropout import DropoutConfig, DropoutRegularizer, GradientPathDropout
from harness.regularizers.l2 import L2Config, L2Regularizer, l2_penalty
from harness.regularizers.layer_norm import LayerNormConfig, LayerNormRegularizer
from harness.regularizers.reset import ResetConfig, ResetRegularizer
from harness.regularizers.spectral_norm import SpectralNormConfig, SpectralNormRegularizer
from harness.regularizers.weight_decay import WeightDecayConfig, WeightDecayRegularizer

__all__ = ["ALL_CRITICS", "FLAT_CRITICS", "AugmentationConfig", "AugmentationRegularizer",
           "DropoutConfig", "DropoutRegularizer", "GradientPathDropout", "L2Config",
           "L2Regularizer", "LayerNormConfig", "LayerNormRegularizer", "Regularizer",
           "RegularizerStack", "ResetConfig", "ResetRegularizer", "RunningMoments",
           "SpectralNormConfig", "SpectralNormRegularizer", "WeightDecayConfig",
           "WeightDecayRegularizer", "build_regularizers", "check_regularizers", "l2_penalty"]
