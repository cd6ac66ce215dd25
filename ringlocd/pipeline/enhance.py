"""Stage 1, enhance: the paper's Fourier difference-of-Gaussians (section 2.2.2, Algorithm 1).

The gray image is transformed to the frequency domain, multiplied by the difference of two Gaussian
low-pass transfer functions (sigma 3 px and 15 px, as in the paper), and transformed back. Sigma 3
keeps ring-scale detail (a rim is a few pixels wide) while sigma 15 removes the slowly varying
illumination (flood fall-off, skin shading), so the band between them is where the ring's edges
live. The result is centred at 128, as the paper's ``sub_image(..., 1, 128)``, and scaled so the
strongest 0.1 % of responses reach the ends of the 8-bit range.

The sigmas are in pixels of the full-resolution 1280x800 image; ``scale`` says how much smaller
the image given is (the detector works at half resolution), and the sigmas shrink with it so the
same spatial band is kept.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

SIGMA_DETAIL_PX = 3.0
SIGMA_BACKGROUND_PX = 15.0


@lru_cache(maxsize=8)
def _dog_transfer(shape: tuple[int, int], s_small: float, s_large: float) -> np.ndarray:
    """G(s_small) - G(s_large) in the frequency domain, laid out as cv2.dft's complex output."""
    h, w = shape
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.fftfreq(w)[None, :]
    f2 = fx * fx + fy * fy
    # The Fourier transform of a unit-area Gaussian of sigma s is exp(-2 pi^2 s^2 f^2).
    transfer = np.exp(-2 * np.pi**2 * s_small**2 * f2) - np.exp(-2 * np.pi**2 * s_large**2 * f2)
    both = np.repeat(transfer[..., None], 2, axis=2).astype(np.float32)  # real and imaginary parts
    both.setflags(write=False)
    return both


def enhance(gray: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """The Fourier-enhanced 8-bit copy of ``gray`` (uint8 HxW in, uint8 HxW out)."""
    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise ValueError(f"enhance needs a uint8 HxW image, got {gray.dtype} {gray.shape}")
    spectrum = cv2.dft(gray.astype(np.float32), flags=cv2.DFT_COMPLEX_OUTPUT)
    band = cv2.idft(
        spectrum * _dog_transfer(gray.shape, SIGMA_DETAIL_PX / scale, SIGMA_BACKGROUND_PX / scale),
        flags=cv2.DFT_REAL_OUTPUT | cv2.DFT_SCALE,
    )
    scale = float(np.percentile(np.abs(band[::4, ::4]), 99.9))
    if scale <= 1e-6:  # a flat image has no band-pass content
        return np.full(gray.shape, 128, np.uint8)
    return np.clip(128.0 + band * (127.0 / scale), 0, 255).astype(np.uint8)
