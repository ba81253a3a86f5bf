"""Experiment logs (HDF5 format 1.x) and the insertion simulator.

Imports only the ``model`` layer.  Every rejected log raises
:class:`LogFormatError` (a :class:`needlefuse.model.NeedlefuseError` and a
``ValueError``) naming the file and the object; h5py's own errors never escape.

The simulator (``simulate_*``, ``paper_needle``, the tissue presets, ...) is
imported on first use of one of its names (a module-level ``__getattr__``):
it pulls in ``scipy.signal``, ``scipy.interpolate`` and ``scipy.linalg``
(about 1.5 s), which reading, checking and importing logs never need.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from ._atomic import atomic_output
from ._import_mapping import (
    IMPORT_UNITS,
    ImportMappingError,
    import_mapping,
    import_to_file,
    read_mapping_needle,
)
from ._logformat import read_log, write_log
from ._plausibility import plausibility_warnings
from ._types import (
    ExperimentLog,
    ForceTorqueStream,
    LogFormatError,
    Reference,
    ShapeReference,
    TipReference,
    Trial,
    UltrasoundStream,
)

if TYPE_CHECKING:  # the lazy names, for type checkers and IDEs
    from ._sim_beam import PAPER_NEEDLE_GEOMETRY, paper_needle
    from ._sim_insertion import (
        SIMULATOR_VERSION,
        InsertionProtocol,
        RollSchedule,
        SimulationTruth,
        simulate_benchmark,
        simulate_log,
        simulate_rotation_benchmark,
        simulate_template_benchmark,
        simulate_trial,
    )
    from ._sim_sensors import SensorModel
    from ._sim_template import DEFAULT_TEMPLATE_GAP_M, GridTemplate
    from ._sim_tissue import CONTRAST_TISSUES, TISSUES, TissueLayer, TissuePreset

#: Public name -> the simulator module that defines it (imported on first use).
_LAZY: dict[str, str] = {
    "PAPER_NEEDLE_GEOMETRY": "._sim_beam",
    "paper_needle": "._sim_beam",
    "SIMULATOR_VERSION": "._sim_insertion",
    "InsertionProtocol": "._sim_insertion",
    "RollSchedule": "._sim_insertion",
    "SimulationTruth": "._sim_insertion",
    "simulate_benchmark": "._sim_insertion",
    "simulate_log": "._sim_insertion",
    "simulate_rotation_benchmark": "._sim_insertion",
    "simulate_template_benchmark": "._sim_insertion",
    "simulate_trial": "._sim_insertion",
    "SensorModel": "._sim_sensors",
    "DEFAULT_TEMPLATE_GAP_M": "._sim_template",
    "GridTemplate": "._sim_template",
    "CONTRAST_TISSUES": "._sim_tissue",
    "TISSUES": "._sim_tissue",
    "TissueLayer": "._sim_tissue",
    "TissuePreset": "._sim_tissue",
}


def __getattr__(name: str) -> Any:
    """Import a simulator name on first use (PEP 562); later uses find it in the module."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value  # cached: __getattr__ runs once per name
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "CONTRAST_TISSUES",
    "IMPORT_UNITS",
    "DEFAULT_TEMPLATE_GAP_M",
    "PAPER_NEEDLE_GEOMETRY",
    "SIMULATOR_VERSION",
    "TISSUES",
    "ExperimentLog",
    "ForceTorqueStream",
    "ImportMappingError",
    "GridTemplate",
    "InsertionProtocol",
    "LogFormatError",
    "Reference",
    "RollSchedule",
    "SensorModel",
    "ShapeReference",
    "SimulationTruth",
    "TipReference",
    "TissueLayer",
    "TissuePreset",
    "Trial",
    "UltrasoundStream",
    "atomic_output",
    "import_mapping",
    "import_to_file",
    "paper_needle",
    "plausibility_warnings",
    "read_log",
    "read_mapping_needle",
    "simulate_benchmark",
    "simulate_log",
    "simulate_rotation_benchmark",
    "simulate_template_benchmark",
    "simulate_trial",
    "write_log",
]
