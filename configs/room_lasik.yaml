# The room scene as the post-LASIK eye sees it, focused on the poster (1.5 m).
# Run: vrr run configs/room_lasik.yaml   (override: vrr run configs/room_lasik.yaml rendering.focus_m=0.5)
name: room-lasik-post
seed: 0
output_dir: runs
eye:
  preset: lasik-post
scene:
  name: room
optics:
  psf_method: histogram
  n_rays: 1000000
rendering:
  focus_m: 1.5
  max_layers: 24
  soft_layers: true
  normalize: true
  fill_hidden: true
