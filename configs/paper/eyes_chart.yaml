# Paper figure 2: a Snellen chart at 6 m through five eyes (1 arcmin pixels), eyes relaxed (focus at infinity).
name: paper-eyes-chart
seed: 0
output_dir: runs/paper
scene: {name: eye-chart}
optics: {psf_method: histogram, n_rays: 1000000}
rendering: {focus_m: inf}
sweep:
  eye.preset: [aberration-free, astigmatism, lasik-pre, lasik-post, keratoconus]
