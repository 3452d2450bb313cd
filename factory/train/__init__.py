"""Pix2Pose-style training: crops, model, losses, pose from prediction, metrics."""
