# Parameters of the jfd3_ros/Detector nodelet (loaded into its private namespace by
# launch/detector.launch). Every value below is the built-in default; the nodelet logs the
# values in force at start. A value out of range is refused with an error naming the range and
# the default is used instead. "(runtime)" marks what dynamic_reconfigure can change while
# running (cfg/Detector.cfg), e.g.
#   rosrun dynamic_reconfigure dynparam set /camera/detector score_threshold 0.3
# docs/ros.md describes each parameter in context.

# --- Model and engine ---
# model: a jfd3 .safetensors file (set by the launch files' `model` arg). Missing or invalid:
# NODELET_FATAL with the path and the reason, an ERROR diagnostic, and no topics.
model: ""
threads: 0                   # [0, 256] engine threads; 0 = all hardware threads
# precision: the conv and linear GEMMs in fp32, or bf16 on CPUs with AVX512-BF16 (faster frames,
# AP50 within 0.005 on the blurred benchmark: docs/performance.md); bf16 on a CPU without it is
# refused with a warning and fp32 is used.
precision: fp32
score_threshold: 0.3         # [0, 1] detections scoring below are dropped (runtime); 0.3 suits
                             #   the shipped model, whose scores stay under 0.45 (models/README.md)
max_detections: 100          # [1, 300] per frame, best first (runtime)
nms_iou: 0.5                 # [0, 1) drop a box overlapping a better one of its class above this
                             #   IoU; 0 = off, the paper's protocol (the shipped model repeats its
                             #   boxes: models/README.md) (runtime)
# 16-bit (mono16/16UC1) frames are stretched between these percentiles of their pixels before
# detection (and for detection_image): low in [0, 100), high in (0, 100], low < high (runtime).
stretch_low_percent: 1.0
stretch_high_percent: 99.9
# How frame sizes map to the model input:
#   stretch   sizes that are multiples of 32 run natively, others are resized to the nearest
#             multiples of 32 (DEIM's convention)
#   letterbox as stretch, but the aspect ratio is kept and the rest padded
#   native    frames that are not multiples of 32 are refused (an error per frame)
input_size_policy: stretch
input_width: 0               # a fixed model input size (multiples of 32, at most 4096);
input_height: 0              #   0 x 0 = from each frame
max_pixels: 16777216         # [1, 2^28] larger frames are refused (a corrupt header, not a camera)

# --- Input ---
crop_top_rows: 0             # [0, 64] telemetry rows to cut off before detection (e.g. Boson
crop_bottom_rows: 0          #   640x514: 2); boxes stay in the pixels of the image as received
lazy: false                  # subscribe to the image only while an output has subscribers

# --- Bearings (need camera_info) ---
target_frame: ""             # e.g. base_link or the gimbal base; empty = the camera's optical frame
tf_timeout: 0.05             # [0, 1] s to wait for the transform at the image stamp

# --- Outputs ---
publish_detection_image: true   # built only while detection_image has subscribers (runtime)
publish_markers: true           # bearing arrows + labels on markers (runtime)
marker_lifetime: 0.5            # [0.01, 60] s
marker_length: 10.0             # (0, 10000] m, the length of the bearing arrows

# --- Diagnostics ---
stats_window: 100            # [10, 10000] frames over which p50 / p95 / max are taken
expected_rate: 0.0           # [0, 1000] Hz the camera should deliver; 0 = do not check the rate
max_stamp_delay: 1.0         # (0, 3600] s; a longer stamp-to-publish delay is a warning
diagnostic_period: 1.0       # s between /diagnostics messages (diagnostic_updater's parameter)
