"""Upper bounds of the API's parameters, in one place: they protect the service's resources
(time, memory, disk), not the science, whose defaults and validity bounds come from
:mod:`stereotwin.config`."""

MAX_FIT_STEPS = 1_000_000
MAX_BATCH_SIZE = 65_536
MAX_LEARNING_RATE = 10.0
MAX_KAPPA = 1024
MAX_SEED = 2**63 - 1
MAX_CALIBRATION_HULLS = 10_000
MAX_VOXEL_SIZE_NM = 100.0
MAX_TWIN_COUNT = 10_000
MAX_SCENARIO_NAME_LENGTH = 100
