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
#: Smallest voxel and sphere radius, nm (1 pm, far below any pixel): a subnormal length such
#: as 5e-324 nm would overflow the budget's voxel and sphere counts instead of exceeding them.
MIN_LENGTH_NM = 1e-3
MAX_TWIN_COUNT = 10_000
MAX_SCENARIO_NAME_LENGTH = 100

# Segmentation parameters (docs/service.md, "Typed segmentation parameters"): each cap bounds
# a cost the parameter drives; bounds that depend on the image are checked against its size.
#: Gaussian smoothing: a kernel of 8 sigma + 1 taps per pixel and axis (measured 13.9 s at
#: sigma 64 px on 2048 x 2048, load ~7: about 2 min at 32 px on 8192 x 8192), and its reach
#: of 4 sigma at most half the image's shorter side.
MAX_SMOOTHING_SIGMA_PX = 32.0
MAX_SMOOTHING_SIGMA_PER_SIDE = 0.125
#: Rays of the star-shape test: time and samples grow with the rays (16x the default).
MAX_STAR_RAYS = 4096
#: The neighbour test visits ~3 gap^2 offsets per rim pixel (gap^2 of the default 2 px: 25x).
MAX_NEIGHBOUR_GAP_PX = 10.0
#: Thickness edge: every particle's crop is padded by edge_max_offset_px (+ 4.5 px) and the
#: band reaches as far; both are a few pixels by design (defaults 6 and (-1, 4)).
MAX_EDGE_DISTANCE_PX = 32.0
