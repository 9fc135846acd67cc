"""Camera implementations; importing this package registers ("camera", "opencv" | "replay" | "sim" | "genicam").

genicam_camera imports its library (harvesters, the `genicam` extra) only when a pair is built.
"""

from drivers.cameras import genicam_camera, opencv_camera, replay_camera, sim_camera  # noqa: F401  (registration)
