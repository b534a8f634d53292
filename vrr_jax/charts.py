"""Charts a run writes next to its images: contact sheets, PSF stacks, fits.

Figures are ``matplotlib.figure.Figure`` objects made without pyplot, so the library never selects
or switches a backend (a notebook's inline figures keep working after a chart is written).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["contact_sheet", "psf_chart", "fit_chart", "residual_chart", "save_figure", "new_figure",
           "shack_hartmann_chart"]


def new_figure(nrows: int = 1, ncols: int = 1, **subplots):
    """``(figure, axes)`` like ``pyplot.subplots`` but outside pyplot (no backend, nothing global);
    ``figsize`` and ``constrained_layout`` go to the figure, the rest to ``Figure.subplots``."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=subplots.pop("figsize", None), constrained_layout=subplots.pop("constrained_layout", False))
    return fig, fig.subplots(nrows, ncols, **subplots)


def save_figure(fig, path: str | Path, *, dpi: int = 110) -> Path:
    """Save a matplotlib figure atomically (temporary sibling + rename)."""
    from .io import atomic_output

    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=Path(path).suffix.lstrip(".") or "png")
    return Path(path)


def contact_sheet(path: str | Path, images, labels, *, title: str = "", ncols: int | None = None,
                  row_labels=None, dpi: int = 110) -> Path:
    """Linear images in a grid (sRGB-encoded for display), row-major, one title each; ``row_labels``
    name the rows (left margin)."""
    from .io import linear_to_srgb

    n = len(images)
    ncols = ncols or min(n, 5)
    nrows = -(-n // ncols)
    fig, axes = new_figure(nrows, ncols, figsize=(2.7 * ncols, 2.4 * nrows), constrained_layout=True, squeeze=False)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    for ax, img, label in zip(axes.ravel(), images, labels):
        ax.imshow(linear_to_srgb(np.clip(np.asarray(img), 0.0, 1.0)))
        ax.set_xticks([])
        ax.set_yticks([])
        if label:
            ax.set_title(label, fontsize=7)
    for ax, label in zip(axes[:, 0], row_labels or ()):
        ax.set_ylabel(label, fontsize=9)
    if title:
        fig.suptitle(title, fontsize=9)
    return save_figure(fig, path, dpi=dpi)


def psf_chart(path: str | Path, psfs, defocus_D, pixel_arcmin: float, *, max_panels: int = 8) -> Path:
    """The depth PSFs (square-root stretch), each titled with its defocus; at most ``max_panels``."""
    psfs = np.asarray(psfs)
    idx = np.unique(np.linspace(0, len(psfs) - 1, min(max_panels, len(psfs))).round().astype(int))
    fig, axes = new_figure(1, len(idx), figsize=(2.2 * len(idx), 2.4), constrained_layout=True, squeeze=False)
    half = psfs.shape[-1] * pixel_arcmin / 2
    for ax, k in zip(axes[0], idx):
        # Rows grow downward, row → −y (README): the top row is +y, so the vertical axis runs up.
        ax.imshow(np.sqrt(psfs[k]), cmap="magma", extent=(-half, half, -half, half))
        ax.set_title(f"{float(np.asarray(defocus_D)[k]):+.2f} D", fontsize=8)
        ax.set_xlabel("arcmin (+x right)", fontsize=7)
    axes[0][0].set_ylabel("arcmin (+y up)", fontsize=7)
    return save_figure(fig, path)


def fit_chart(path: str | Path, names, fitted_um, standard_error_um, truth_um=None) -> Path:
    """Fitted coefficients with 2σ error bars (and the truth when known)."""
    x = np.arange(len(names))
    fig, ax = new_figure(figsize=(1.0 + 0.6 * len(names), 3.2), constrained_layout=True)
    ax.errorbar(x, fitted_um, yerr=2 * np.asarray(standard_error_um), fmt="o", capsize=3, label="fit ± 2σ")
    if truth_um is not None:
        ax.plot(x, truth_um, "kx", label="truth")
    ax.axhline(0, color="gray", lw=0.5)
    ax.set_xticks(x, names, fontsize=8)
    ax.set_ylabel("µm")
    ax.legend(fontsize=7)
    return save_figure(fig, path)


def residual_chart(path: str | Path, residual, noise_sigma: float) -> Path:
    """The fit's residual image (prediction − observed, channel mean) in units of the noise σ;
    left-out pixels (border, depth edges, user mask) are exactly 0 and shown grey."""
    r = np.asarray(residual, dtype=np.float64)
    r = r.mean(axis=-1) if r.ndim == 3 else r
    scale = noise_sigma if noise_sigma and np.isfinite(noise_sigma) and noise_sigma > 0 else max(np.std(r), 1e-12)
    fig, ax = new_figure(figsize=(4.2, 3.4), constrained_layout=True)
    im = ax.imshow(r / scale, cmap="RdBu_r", vmin=-4, vmax=4)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title("residual (prediction − photo) / σ", fontsize=8)
    fig.colorbar(im, ax=ax, shrink=0.8)
    return save_figure(fig, path)


def eye_chart(path: str | Path, wavefront_um, pupil_radius_mm: float, psf, pixel_arcmin: float, quality,
              title: str = "") -> Path:
    """An eye at a glance: its wavefront map (µm over the pupil, ANSI frame: +x right, +y up; NaN
    outside), its PSF (square-root stretch, arcmin, +y up) and its radial MTF against the
    diffraction limit (``quality``: :func:`vrr_jax.metrics.image_quality` at the same pupil and defocus)."""
    w = np.asarray(wavefront_um, np.float64)
    p = np.asarray(psf, np.float64)
    c = quality.curves
    fig, (a, b, m) = new_figure(1, 3, figsize=(12.0, 3.6), constrained_layout=True)
    r = pupil_radius_mm
    im = a.imshow(w, cmap="RdBu_r", extent=(-r, r, -r, r), vmin=-np.nanmax(np.abs(w)), vmax=np.nanmax(np.abs(w)))
    fig.colorbar(im, ax=a, label="wavefront (µm)")
    a.set_xlabel("x (mm, +x right)")
    a.set_ylabel("y (mm, +y up)")
    a.set_title(f"wavefront, RMS {quality.rms_um:.3f} µm", fontsize=9)
    n = p.shape[0]
    keep = int(min(n // 2, max(10, np.ceil(4 * quality.ee50_radius_arcmin / pixel_arcmin))))  # 4 × the EE50 radius
    p = np.clip(p[n // 2 - keep:n // 2 + keep + 1, n // 2 - keep:n // 2 + keep + 1], 0.0, None)
    half = p.shape[0] * pixel_arcmin / 2
    b.imshow(np.sqrt(p / p.max()), cmap="magma", extent=(-half, half, -half, half))
    b.set_xlabel("arcmin (+x right)")
    b.set_ylabel("arcmin (+y up)")
    b.set_title(f"PSF ({quality.psf_method}), Strehl {quality.strehl:.3g}", fontsize=9)
    m.plot(c["mtf_cpd"], c["mtf_dl"], "k--", lw=1, label="diffraction-limited")
    m.plot(c["mtf_cpd"], c["mtf"], lw=1.5, label="eye")
    m.set_xlim(0, min(60.0, max(c["mtf_cpd"])))
    m.set_ylim(0, 1.02)
    m.set_xlabel("spatial frequency (cycles/degree)")
    m.set_ylabel("MTF (radial average)")
    m.legend(fontsize=8)
    fig.suptitle(title or f"at {quality.defocus_D:+g} D; {quality.acuity_text()}", fontsize=9)
    return save_figure(fig, path)


def quality_chart(path: str | Path, quality) -> Path:
    """An eye's radial MTF against the diffraction-limited one (cycles/degree) and its encircled energy
    (arcmin), from :func:`vrr_jax.metrics.image_quality`."""
    c = quality.curves
    fig, (left, right) = new_figure(1, 2, figsize=(8.4, 3.2), constrained_layout=True)
    left.plot(c["mtf_cpd"], c["mtf_dl"], "k--", lw=1, label="diffraction-limited")
    left.plot(c["mtf_cpd"], c["mtf"], lw=1.5, label=f"eye (Strehl {quality.strehl:.3f})")
    left.set_xlim(0, min(60.0, max(c["mtf_cpd"])))
    left.set_ylim(0, 1.02)
    left.set_xlabel("spatial frequency (cycles/degree)")
    left.set_ylabel("MTF (radial average)")
    left.legend(fontsize=8)
    right.plot(c["ee_arcmin"], c["ee"], lw=1.5)
    right.axhline(0.5, color="0.6", lw=0.8)
    right.axvline(quality.ee50_radius_arcmin, color="0.6", lw=0.8)
    right.set_xlabel("radius (arcmin)")
    right.set_ylabel("encircled energy")
    right.set_ylim(0, 1.02)
    fig.suptitle(f"image quality at {quality.defocus_D:+g} D ({quality.psf_method} PSFs); {quality.acuity_text()}",
                 fontsize=9)
    return save_figure(fig, path)


def shack_hartmann_chart(path: str | Path, spot_image, measurement, wavefront_um, *, pixel_size_um: float,
                         focal_length_mm: float, arrow_gain: float | None = None, title: str = "") -> Path:
    """A Shack–Hartmann measurement at a glance: the spot frame (square-root stretch) with each used spot's
    motion from its reference as an arrow (× ``arrow_gain``, default: the longest drawn 0.6 pitch), the
    lenslet map (each used cell drawn and coloured by the slope it measured; excluded lenslets red,
    lattice sites without a spot black ×, the normalisation pupil dashed) and the fitted wavefront over
    the normalisation pupil (``wavefront_um``: :func:`vrr_jax.metrics.wavefront_map_um`; NaN outside).

    ``measurement``: a :class:`vrr_jax.shack_hartmann.SlopeMeasurement` (pupil frame: +x right, +y up, mm
    from its ``pupil_centre_mm``; the frame's rows grow toward −y)."""
    import matplotlib
    from matplotlib.patches import Circle, Polygon

    m = measurement
    img = np.asarray(spot_image, np.float64)
    rows, cols = img.shape
    pix_mm = pixel_size_um / 1000.0
    cx, cy = m.pupil_centre_mm
    col = (np.asarray(m.x_mm) + cx) / pix_mm + 0.5 * (cols - 1)
    row = 0.5 * (rows - 1) - (np.asarray(m.y_mm) + cy) / pix_mm
    d_col = np.asarray(m.slope_x_mrad) * focal_length_mm / pixel_size_um  # spot motion, px
    d_row = -np.asarray(m.slope_y_mrad) * focal_length_mm / pixel_size_um
    longest = float(np.max(np.hypot(d_col, d_row))) or 1.0
    gain = arrow_gain or 0.6 * m.lenslet_pitch_mm / pix_mm / longest

    fig, (a, b, c) = new_figure(1, 3, figsize=(14.0, 4.4), constrained_layout=True)
    a.imshow(np.sqrt(np.clip(img - np.median(img), 0.0, None)), cmap="gray", origin="upper")
    a.quiver(col, row, gain * d_col, -gain * d_row, color="tab:orange", angles="xy", scale_units="xy", scale=1.0,
             width=0.003)
    a.set_title(f"spot frame; arrows: spot motion × {gain:.0f} (longest {longest:.2f} px)", fontsize=9)
    a.set_xlabel("column (+x)")
    a.set_ylabel("row (−y)")

    cell = m.lenslet_aperture_mm
    slope = np.hypot(m.slope_x_mrad, m.slope_y_mrad)
    cmap = matplotlib.colormaps["viridis"]
    norm = matplotlib.colors.Normalize(vmin=0.0, vmax=float(slope.max()) or 1.0)
    for x, y, s in zip(m.x_mm, m.y_mm, slope):
        if cell is not None:
            b.add_patch(Polygon(cell + [x, y], closed=True, facecolor=cmap(norm(s)), edgecolor="0.3", lw=0.4))
        else:
            b.add_patch(Circle((x, y), 0.4 * m.lenslet_pitch_mm, facecolor=cmap(norm(s)), edgecolor="0.3", lw=0.4))
    for e in m.excluded:
        b.plot(e.x_mm, e.y_mm, "s", color="tab:red", ms=5)
    if m.layout is not None and len(m.layout.missing_mm):
        missing = np.asarray(m.layout.missing_mm) - [cx, cy]
        b.plot(missing[:, 0], missing[:, 1], "kx", ms=7)
    r = 0.5 * m.pupil_diameter_mm
    b.add_patch(Circle((0.0, 0.0), r, fill=False, ls="--", color="k", lw=0.8))
    b.set_xlim(-1.05 * r, 1.05 * r)
    b.set_ylim(-1.05 * r, 1.05 * r)
    b.set_aspect("equal")
    fig.colorbar(matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap), ax=b, label="|slope| (mrad)")
    kind = m.layout.describe().replace(", ", "\n", 1) if m.layout is not None else ""
    b.set_title(f"{m.n_lenslets} lenslets used, {len(m.excluded)} excluded; {kind}", fontsize=8)
    b.set_xlabel("x (mm, +x right)")
    b.set_ylabel("y (mm, +y up)")

    w = np.asarray(wavefront_um, np.float64)
    lim = float(np.nanmax(np.abs(w)))
    im = c.imshow(w, cmap="RdBu_r", extent=(-r, r, -r, r), vmin=-lim, vmax=lim)
    fig.colorbar(im, ax=c, label="wavefront (µm)")
    c.set_title(f"fitted wavefront over the {m.pupil_diameter_mm:g} mm normalisation pupil", fontsize=9)
    c.set_xlabel("x (mm, +x right)")
    c.set_ylabel("y (mm, +y up)")
    if title:
        fig.suptitle(title, fontsize=9)
    return save_figure(fig, path)
