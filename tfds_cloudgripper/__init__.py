"""CloudGripper-Push-1K for TFDS: `import tfds_cloudgripper` registers `cloudgripper_push`.

Then `tfds.data_source("cloudgripper_push/ball_single", ...)` (no TensorFlow
needed) or `tfds.load(...)` read it; `CloudgripperPushConfig` builds a subset at
other settings, and `tfds_cloudgripper.build.build` prepares one from raw data.
Importing this package imports tensorflow_datasets but not TensorFlow.
"""

from tfds_cloudgripper.cloudgripper_push import CloudgripperPushConfig

__all__ = ["CloudgripperPushConfig"]
