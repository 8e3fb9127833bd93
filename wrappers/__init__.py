"""Per-agent Gymnasium views over the shared line (imported as ``gantry_sb3.wrappers``)."""
