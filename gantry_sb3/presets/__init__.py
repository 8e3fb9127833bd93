"""The shipped presets: YAML files beside this module (read by :mod:`gantry_sb3.config.files`)."""
