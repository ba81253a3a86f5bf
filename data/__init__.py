"""Experiment logs (HDF5 format 1.x) and the insertion simulator.

Imports only the ``model`` layer.  Every rejected log raises
:class:`LogFormatError` (a :class:`needlefuse.model.NeedlefuseError` and a
``ValueError``) naming the file and the object; h5py's own errors never escape.
"""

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
from ._sim_tissue import TISSUES, TissueLayer, TissuePreset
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

__all__ = [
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
