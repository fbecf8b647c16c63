"""Named constants of the synthetic KITTI generator, each with where it comes from.

Calibration: the matrices of a real KITTI object-benchmark frame, copied as numbers so that the
package never reads the dataset at run time. The three frames (velodyne, camera-0, rectified
camera-0) therefore differ exactly as in the real data.
"""

from __future__ import annotations

import numpy as np

from monojsg.geometry import KITTI_CLASS_MEAN_HWL

# --- calibration: KITTI object benchmark, training/calib/000001.txt (recording 2011_09_26, 1242×375) ----

#: Image size (width, height) of the frames that carry this calibration (training/image_2/000001.png).
KITTI_IMAGE_SIZE = (1242, 375)

KITTI_P0 = np.array(
    [[7.215377e02, 0.0, 6.095593e02, 0.0], [0.0, 7.215377e02, 1.728540e02, 0.0], [0.0, 0.0, 1.0, 0.0]]
)
KITTI_P1 = np.array(
    [[7.215377e02, 0.0, 6.095593e02, -3.875744e02], [0.0, 7.215377e02, 1.728540e02, 0.0], [0.0, 0.0, 1.0, 0.0]]
)
KITTI_P2 = np.array(
    [
        [7.215377e02, 0.0, 6.095593e02, 4.485728e01],
        [0.0, 7.215377e02, 1.728540e02, 2.163791e-01],
        [0.0, 0.0, 1.0, 2.745884e-03],
    ]
)
KITTI_P3 = np.array(
    [
        [7.215377e02, 0.0, 6.095593e02, -3.395242e02],
        [0.0, 7.215377e02, 1.728540e02, 2.199936e00],
        [0.0, 0.0, 1.0, 2.729905e-03],
    ]
)
KITTI_R0_RECT = np.array(
    [
        [9.999239e-01, 9.837760e-03, -7.445048e-03],
        [-9.869795e-03, 9.999421e-01, -4.278459e-03],
        [7.402527e-03, 4.351614e-03, 9.999631e-01],
    ]
)
KITTI_TR_VELO_TO_CAM = np.array(
    [
        [7.533745e-03, -9.999714e-01, -6.166020e-04, -4.069766e-03],
        [1.480249e-02, 7.280733e-04, -9.998902e-01, -7.631618e-02],
        [9.998621e-01, 7.523790e-03, 1.480755e-02, -2.717806e-01],
    ]
)
KITTI_TR_IMU_TO_VELO = np.array(
    [
        [9.999976e-01, 7.553071e-04, -2.035826e-03, -8.086759e-01],
        [-7.854027e-04, 9.998898e-01, -1.482298e-02, 3.195559e-01],
        [2.024406e-03, 1.482454e-02, 9.998881e-01, -7.997231e-01],
    ]
)

# --- sensor rig -------------------------------------------------------------------------------------------

#: Height of the velodyne above the road (m): KITTI setup page / Geiger et al. IJRR 2013, Fig. 3 (1.73 m).
LIDAR_HEIGHT = 1.73

#: HDL-64E S2 vertical angles (deg): upper block of 32 lasers from +2.0° to −8.33°, lower block of 32
#: from −8.83° to −24.8° (Velodyne HDL-64E S2 manual: 26.8° vertical field, ~1/3° and ~1/2° spacing).
HDL64_UPPER_DEG = (2.0, -8.33)
HDL64_LOWER_DEG = (-8.83, -24.8)
HDL64_BEAMS_PER_BLOCK = 32
#: Azimuth step (deg). The HDL-64E gives 0.08° at 5 Hz to 0.35° at 20 Hz; KITTI records at 10 Hz
#: (~0.17°); 0.16° gives ~2250 columns, i.e. ~120k returns per scan as in the real KITTI files.
HDL64_AZIMUTH_STEP_DEG = 0.16
#: Usable range (m): the HDL-64E's 120 m specification; returns nearer than MIN are dropped.
LIDAR_MAX_RANGE = 120.0
LIDAR_MIN_RANGE = 1.0
#: Range noise: zero-mean Gaussian, truncated at RANGE_NOISE_CLIP (HDL-64E accuracy "< 2 cm, 1σ").
RANGE_NOISE_STD = 0.012
RANGE_NOISE_CLIP = 0.03
#: Probability that a return is lost (base), and on glass (dark, specular surfaces return little).
LIDAR_DROPOUT = 0.03
LIDAR_DROPOUT_GLASS = 0.5

# --- object statistics ------------------------------------------------------------------------------------

#: Mean (h, w, l) per class in metres: the project's one table (:data:`monojsg.geometry.KITTI_CLASS_MEAN_HWL`).
CLASS_MEAN_HWL = {c: KITTI_CLASS_MEAN_HWL[c] for c in ("Car", "Van", "Pedestrian", "Cyclist")}
#: Standard deviation of (h, w, l) per class (m), approximate KITTI training-set spread (rounded).
CLASS_STD_HWL = {
    "Car": (0.14, 0.10, 0.43),
    "Van": (0.30, 0.16, 0.56),
    "Pedestrian": (0.11, 0.14, 0.23),
    "Cyclist": (0.09, 0.12, 0.18),
}
#: Clamp of (h, w, l) draws to mean ± CLASS_DIM_CLAMP · std (no degenerate or giant objects).
CLASS_DIM_CLAMP = 2.5
#: Class frequencies of the drawn objects (Car most, as in KITTI: ~70 % of the labelled objects).
CLASS_PROBS = {"Car": 0.66, "Van": 0.08, "Pedestrian": 0.16, "Cyclist": 0.10}

#: Objects per frame (inclusive) and their depth range (m, bottom-centre camera z), issue 3.
OBJECTS_PER_FRAME = (2, 12)
DEPTH_RANGE = (4.0, 60.0)
#: Far objects labelled DontCare (KITTI marks unlabelled far / unclear regions that way).
DONTCARE_PER_FRAME = (0, 2)
DONTCARE_DEPTH_RANGE = (62.0, 85.0)
#: Minimum gap between two objects' bird's-eye footprints (m), so boxes (even with the 0.1 m NOC margin)
#: never touch.
MIN_OBJECT_GAP = 0.3
#: Minimum camera depth of any object corner (m): nothing reaches the camera's near field.
MIN_CORNER_DEPTH = 1.5

# --- labels -----------------------------------------------------------------------------------------------

#: Occlusion level from the visible fraction of the in-image silhouette: level 0 at ≥ 0.9, 1 at ≥ 0.5,
#: 2 at ≥ 0.1, else 3 (KITTI: 0 fully visible, 1 partly, 2 largely occluded, 3 unknown).
OCCLUSION_VISIBLE_THRESHOLDS = (0.9, 0.5, 0.1)
#: An object needs at least this many visible pixels to be labelled (fewer: "entirely hidden").
MIN_VISIBLE_PIXELS = 1

#: Light falloff of distance haze (m): colour mixes towards the horizon colour by 1 − exp(−t / FOG).
FOG_DISTANCE_RANGE = (250.0, 600.0)
