"""The whole configuration: one section per stage."""

from __future__ import annotations

from .base import _Section
from .calibrate import CalibrateConfig
from .cloud import CompareConfig, FilterConfig, ReconstructConfig
from .device import DeviceConfig, InputConfig, OutputConfig
from .simulate import SimulateConfig
from .theta import EstimateConfig, RefineConfig, SlopeConfig, StartConfig


class VilmaConfig(_Section):
    """The whole configuration; one section per pipeline stage."""

    device: DeviceConfig = DeviceConfig()
    input: InputConfig = InputConfig()
    output: OutputConfig = OutputConfig()
    simulate: SimulateConfig = SimulateConfig()
    estimate: EstimateConfig = EstimateConfig()
    start: StartConfig = StartConfig()
    reconstruct: ReconstructConfig = ReconstructConfig()
    filter: FilterConfig = FilterConfig()
    refine: RefineConfig = RefineConfig()
    slope: SlopeConfig = SlopeConfig()
    compare: CompareConfig = CompareConfig()
    calibrate: CalibrateConfig = CalibrateConfig()
