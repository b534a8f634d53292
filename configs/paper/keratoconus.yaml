# Paper figure 4: keratoconus against a normal eye on the chart, at a 6 mm and a 4 mm pupil.
name: paper-keratoconus
seed: 0
output_dir: runs/paper
scene: {name: eye-chart}
optics: {psf_method: histogram, n_rays: 1000000}
rendering: {focus_m: inf}
sweep:
  eye.preset: [aberration-free, keratoconus]
  eye.pupil_diameter_mm: [6.0, 4.0]
