"""StereoTwin worker: claims jobs from the queue and runs the science layer."""
