"""vrr_jax: differentiable vision-realistic rendering from the measured optics of an eye."""

from . import clinical, io, scenes, zernike
from .eye import PRESETS, Eye, preset
from .inverse import ImageFit, fit_image
from .ospsf import OSPSF, ospsf
from .psf import PSFStack, defocus_for_depth, depth_psfs, psf_stack
from .reference import LayeredScene, render_reference
from .render import render, render_layers
from .shack_hartmann import LensletArray, simulate_spots, slopes_from_spots
from .slope_fit import fit_slopes

__all__ = ["Eye", "PRESETS", "preset", "clinical", "zernike", "LensletArray", "simulate_spots",
           "slopes_from_spots", "fit_slopes", "depth_psfs", "psf_stack", "PSFStack", "defocus_for_depth",
           "OSPSF", "ospsf", "render", "render_layers", "LayeredScene", "render_reference", "io", "scenes",
           "fit_image", "ImageFit"]
__version__ = "0.1.0"
