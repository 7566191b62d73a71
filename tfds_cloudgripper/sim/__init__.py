"""CloudGripper-Push simulator: pymunk physics (`physics`) and OpenCV cameras (`render`).

`tfds_cloudgripper.simulate` drives both and writes the released folder layout.
"""
