"""OnePose: one-shot 6D object pose estimation without CAD models. Packages by role; see README "Pipeline"."""
