"""The `cloudgripper_push` TFDS builder (importing this module registers it)."""

from tfds_cloudgripper.cloudgripper_push.cloudgripper_push_dataset_builder import (
    Builder,
    BuildError,
    CloudgripperPushConfig,
    config_name,
)

__all__ = ["BuildError", "Builder", "CloudgripperPushConfig", "config_name"]
