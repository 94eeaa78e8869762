"""One typed, validated configuration for every command.

A TOML file (see ``configs/vilma.toml``) is read into :class:`VilmaConfig`; unknown keys are
rejected, values are checked for physical plausibility (a radius given in millimetres is caught),
and ``--set section.key=value`` overrides are applied before validation. The code's defaults are
the paper's device, and ``configs/vilma.toml`` spells out exactly these defaults.

The schema (one module per group of stages: :mod:`.device`, :mod:`.theta`, :mod:`.cloud`,
:mod:`.simulate`, and :mod:`.vilma` for the whole) apart from its loader (:mod:`.loader`).
"""

from .calibrate import CalibrateConfig, CalibrationParameter
from .cloud import (
    CoarseAlignment,
    CompareConfig,
    FilterConfig,
    OutlierMethod,
    ReconstructConfig,
    ReconstructMode,
    RegistrationBackend,
    SinScore,
)
from .device import (
    CloudFormat,
    DeviceConfig,
    InputConfig,
    OutputConfig,
    PcdCoordinateType,
    RollingDirection,
)
from .loader import Override, config_keys, config_to_toml, load_config, parse_override
from .simulate import (
    SimMotionConfig,
    SimSensorConfig,
    SimTlsConfig,
    SimulateConfig,
    SlipEventConfig,
    SlipKind,
)
from .theta import (
    ChannelStatistic,
    DataLoss,
    EstimateConfig,
    InitialPhase,
    JerkLoss,
    RefineConfig,
    RefineModel,
    RefineSolver,
    SlopeConfig,
    SlopeSource,
    StartConfig,
    StartMethod,
)
from .vilma import VilmaConfig

__all__ = [
    "CalibrateConfig",
    "CalibrationParameter",
    "ChannelStatistic",
    "CloudFormat",
    "CoarseAlignment",
    "CompareConfig",
    "DataLoss",
    "DeviceConfig",
    "EstimateConfig",
    "FilterConfig",
    "InitialPhase",
    "InputConfig",
    "JerkLoss",
    "OutlierMethod",
    "OutputConfig",
    "PcdCoordinateType",
    "ReconstructConfig",
    "ReconstructMode",
    "RefineConfig",
    "RefineModel",
    "RefineSolver",
    "RegistrationBackend",
    "RollingDirection",
    "SimMotionConfig",
    "SimSensorConfig",
    "SimTlsConfig",
    "SimulateConfig",
    "SinScore",
    "SlipEventConfig",
    "SlipKind",
    "Override",
    "SlopeConfig",
    "SlopeSource",
    "StartConfig",
    "StartMethod",
    "VilmaConfig",
    "config_keys",
    "config_to_toml",
    "load_config",
    "parse_override",
]
