# Paper figure 1: the room (planes at 0.5, 1.5, 4 m) through five eyes, focused on the poster at 1.5 m.
# Run: vrr run configs/paper/eyes_room.yaml   (or python experiments/paper_figures.py for all figures)
name: paper-eyes-room
seed: 0
output_dir: runs/paper
scene: {name: room}
optics: {psf_method: histogram, n_rays: 1000000}
rendering: {focus_m: 1.5}
sweep:
  eye.preset: [aberration-free, astigmatism, lasik-pre, lasik-post, keratoconus]
