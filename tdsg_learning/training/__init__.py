"""Training: the stage runner (`trainer`), run directories (`rundir`), `presets`, the `policy` loader."""
