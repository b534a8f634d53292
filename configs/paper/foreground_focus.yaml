# Paper figure 5: the motorcycle photo (depths 0.5-1.2 m) focused on the foreground (0.55 m): the background blurs;
# against focus on the background (1.1 m). Aberration-free eye, 6 mm pupil.
name: paper-foreground-focus
seed: 0
output_dir: runs/paper
eye: {preset: aberration-free}
scene: {name: motorcycle}
optics: {psf_method: histogram, n_rays: 1000000}
rendering: {max_layers: 24}
sweep:
  rendering.focus_m: [0.55, 1.1]
