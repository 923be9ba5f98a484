"""The human stage: CorrAE correspondences, body fitting, temporal optimisation, baselines."""
