"""Pure camera geometry (numpy/scipy only): camera model, Tsai solver, vehicle templates,
self-calibration from vehicles, ground homography and geo-referencing."""
