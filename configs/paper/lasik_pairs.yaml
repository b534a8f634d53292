# Paper figure 3: a LASIK patient before and after, on the Middlebury motorcycle photo focused at 0.67 m (its median depth).
name: paper-lasik-pairs
seed: 0
output_dir: runs/paper
scene: {name: motorcycle}
optics: {psf_method: histogram, n_rays: 1000000}
rendering: {focus_m: 0.67, max_layers: 16}
sweep:
  eye.preset: [lasik-pre, lasik-post]
