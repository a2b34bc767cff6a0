"""keypoints package."""
