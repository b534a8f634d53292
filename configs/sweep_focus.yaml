# Focus sweep on the motorcycle photo for the keratoconus eye: one sub-folder per focus, one table.
name: motorcycle-keratoconus-focus
seed: 0
output_dir: runs
eye:
  preset: keratoconus
scene:
  name: motorcycle
rendering:
  max_layers: 12
sweep:
  rendering.focus_m: [0.5, 1.0, 3.0]
