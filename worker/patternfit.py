"""Marker corners from the whole marker, for motion blur beyond a module.

worker.edges finds each outer edge between the black border and the white quiet zone, both a
module wide. Once a motion blur is longer than about a module, the two plateaus an edge profile
needs are never reached: the border's inner side runs into the data bits, the quiet zone's outer
side into whatever is behind the plate, and the edges shift by a pixel or more (on the murky
scene's 55 px markers under 10-15 px of blur, 1-2.7 px: hundreds of mm at 19 m).

But the marker's pattern is known from its id. Here the pattern, with its quiet zone, is warped
into the image by the homography of the four corners, area-sampled, and blurred by a fitted
point spread function (an anisotropic Gaussian: its long axis the motion, its short one the
lens); the corners, the PSF and the two grey levels are fitted to the pixels by Gauss-Newton
(Levenberg-Marquardt damping, Huber weights so that a cable across the marker weighs little).
Every module edge of the pattern then tells where the marker is, not only the outer four, and
what lies beyond the quiet zone is left out: pixels whose blurred value owes anything to it are
not fitted.

It costs a few milliseconds a marker, so the measurer asks it only for markers whose edges are
blurred (`blur_px`), and keeps the edge corners otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

TEXELS = 8  # template texels per module
SUPER = 2  # the patch is warped at this many samples per pixel, then area-averaged
QUIET_MODULES = 1  # the white quiet zone round the black border, as the site's plates have
# Markers whose edges' transitions are wider than this many pixels are fitted (the measurer's
# gate, with half a module; worker.edgefit.edge_points' width). A sharp edge reads 2.0-2.6 px
# there on the murky scenes (the speed bench's HD and 4K sea/fog 1.4-2.2), a 4 px blur 3.5-4.1,
# and longer ones 3.5-6.7: it saturates where the blurred border meets the bits, so the gate
# sits just above the sharp edges. The edge corners are good to 0.11-0.25 px up to a 7 px blur
# on the murky scenes' 55 px markers, 0.7-1.4 px at 10-15 px; this fit's 0.05-0.27
# (bench/blur.py).
BLUR_FROM_PX = 3.2
MAX_ITERATIONS = 24  # looks at the pixels, rejected steps included
SETTLED_PX = 0.01
HUBER_K = 2.0  # residuals beyond this many robust sigmas are down-weighted
# A fit whose blur's sigma passes PSF_MAX_MODULES along its long axis, or PSF_SHORT_MAX_MODULES
# along its short one, is not taken. A motion blur leaves the edges along it sharp, and they
# hold the marker's size: on the murky scenes' markers (bench/blur.py) a 15 px blur (two
# modules) fits at 0.71-0.80 of a module along it and 0.08-0.12 across, a sharp marker at
# 0.05-0.10. A lens out of focus softens every edge alike, and a wider blur and a smaller marker
# then look alike: the fault bench's defocus (sigma 0.6 of a module every way) had been fitted
# with its pairs 130-290 mm out, one 1.5 m, and the alarms those raise.
PSF_MAX_MODULES = 1.0
PSF_SHORT_MAX_MODULES = 0.35
MIN_SIDE_PX = 4.0  # a quad with a side shorter than this is not a marker to fit
MAX_SIDE_PX = 80.0  # larger markers are fitted in their patch shrunk to this
OUTLIER_SIGMAS = 3.0  # pixels left out of the second descent
REFIT_SHARE = 0.01  # ... which is not made when it would leave out fewer than this share
OUTSIDE_MAX = 0.02  # a pixel owing more than this share of its value to beyond the quiet zone


@dataclass(frozen=True)
class PatternFit:
    corners_px: np.ndarray  # (4, 2), TL TR BR BL of the black square
    psf_cov_px2: np.ndarray  # (2, 2), the fitted blur's covariance
    levels: tuple[float, float]  # black, white
    residual: float  # robust sigma of the pixel residuals, grey levels
    pixels: int  # pixels fitted
    iterations: int
    converged: bool
    match: float  # correlation of the pixels with the blurred pattern, 1 a perfect likeness


def marker_template(dictionary: cv2.aruco.Dictionary, marker_id: int) -> np.ndarray:
    """The marker's pattern with its quiet zone, 0 black to 1 white, TEXELS per module
    (float32, square)."""
    modules = dictionary.markerSize + 2
    img = cv2.aruco.generateImageMarker(dictionary, marker_id, modules * TEXELS)
    q = QUIET_MODULES * TEXELS
    return np.pad(img.astype(np.float32) / 255.0, q, constant_values=1.0)


def blur_estimate(gray: np.ndarray, corners_px: np.ndarray) -> tuple[float, np.ndarray] | None:
    """How wide the marker's edges are, px, across each pair of its sides (contrast over the
    steepest gradients across them): the wider of the two, about the blur's length along its
    worst direction (1.5-2.5 px when sharp), and a PSF covariance (2, 2) guessed from both.
    None when the marker is off the frame, has no contrast, or its corners are no numbers."""
    c = np.asarray(corners_px, dtype=np.float64)
    if not np.all(np.isfinite(c)):
        return None
    h, w = gray.shape[:2]
    x0, y0 = math.floor(c[:, 0].min()), math.floor(c[:, 1].min())
    x1, y1 = math.ceil(c[:, 0].max()) + 1, math.ceil(c[:, 1].max()) + 1
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h or x1 - x0 < 8 or y1 - y0 < 8:
        return None
    patch = gray[y0:y1, x0:x1].astype(np.float32)
    gx = (cv2.Sobel(patch, cv2.CV_32F, 1, 0, ksize=3) / 8.0)[1:-1, 1:-1].ravel()
    gy = (cv2.Sobel(patch, cv2.CV_32F, 0, 1, ksize=3) / 8.0)[1:-1, 1:-1].ravel()
    lo, hi = np.percentile(patch, (3.0, 97.0))
    if hi - lo < 4.0:
        return None
    cov = np.zeros((2, 2))
    widths = []
    for j in (0, 1):  # across sides 0 and 2, then across sides 1 and 3
        v = c[j + 1] - c[j] + c[j + 2] - c[(j + 3) % 4]
        n = np.array([-v[1], v[0]]) / max(float(np.linalg.norm(v)), 1e-9)
        steep = float(np.percentile(np.abs(gx * n[0] + gy * n[1]), 99.5))
        width = float(hi - lo) / max(steep, 1e-6)
        widths.append(width)
        cov += (width * width / 12.0) * np.outer(n, n)
    return max(widths), cov + 0.05 * np.eye(2)


def _psf(params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The kernel (float32, odd square) and covariance of PSF parameters (log sxx, log syy,
    atanh of the correlation): smooth everywhere, never degenerate."""
    sxx, syy = math.exp(params[0]), math.exp(params[1])
    sxy = math.tanh(params[2]) * math.sqrt(sxx * syy)
    cov = np.array([[sxx, sxy], [sxy, syy]])
    inv = np.linalg.inv(cov)
    r = max(1, math.ceil(3.0 * math.sqrt(max(sxx, syy))))
    ys, xs = np.mgrid[-r : r + 1, -r : r + 1].astype(np.float64)
    k = np.exp(-0.5 * (inv[0, 0] * xs * xs + 2.0 * inv[0, 1] * xs * ys + inv[1, 1] * ys * ys))
    return (k / k.sum()).astype(np.float32), cov


def _psf_params(cov: np.ndarray) -> np.ndarray:
    """_psf's parameters of a covariance."""
    sxx, syy = max(float(cov[0, 0]), 0.05), max(float(cov[1, 1]), 0.05)
    rho = float(np.clip(cov[0, 1] / math.sqrt(sxx * syy), -0.95, 0.95))
    return np.array([math.log(sxx), math.log(syy), math.atanh(rho)])


def _homography(corners_px: np.ndarray, modules: int, box: tuple[int, int]) -> np.ndarray:
    """Template texel -> supersampled patch pixel, for the black square's corners (patch
    origin at box)."""
    q, s = QUIET_MODULES * TEXELS, modules * TEXELS
    src = np.array([[q, q], [q + s, q], [q + s, q + s], [q, q + s]], np.float64) - 0.5
    dst = (np.asarray(corners_px, np.float64) - np.asarray(box, np.float64) + 0.5) * SUPER - 0.5
    return cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32)).astype(
        np.float64
    )


class _Model:
    """The rendered marker over one patch, and its derivatives."""

    def __init__(self, gray: np.ndarray, template: np.ndarray, modules: int, box, size):
        self.template = template
        self.modules = modules
        self.box = box  # (x0, y0)
        self.size = size  # (w, h)
        self.module_px = math.inf  # a module's size here, px (fit_pattern sets it)
        x0, y0 = box
        w, h = size
        self.observed = gray[y0 : y0 + h, x0 : x0 + w].astype(np.float64)
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
        # pixel centres in supersampled patch coordinates (SUPER samples per pixel)
        self.centres = np.stack(
            [(xs + 0.5) * SUPER - 0.5, (ys + 0.5) * SUPER - 0.5, np.ones_like(xs)]
        )
        self.ones = np.ones_like(template)

    def render(self, corners_px: np.ndarray, kernel: np.ndarray, usable: bool):
        """(blurred pattern, homography, and with usable the pixels it can be fitted on: whose
        blurred value owes under OUTSIDE_MAX to beyond the quiet zone, off the patch's rim)."""
        w, h = self.size
        H = _homography(corners_px, self.modules, self.box)
        flags = cv2.INTER_LINEAR
        big = cv2.warpPerspective(
            self.template, H, (w * SUPER, h * SUPER), flags=flags, borderValue=1.0
        )
        area = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)
        blurred = cv2.filter2D(area, -1, kernel, borderType=cv2.BORDER_REPLICATE)
        if not usable:
            return blurred, H, None
        inside = cv2.warpPerspective(
            self.ones, H, (w * SUPER, h * SUPER), flags=flags, borderValue=0.0
        )
        ins = cv2.resize(inside, (w, h), interpolation=cv2.INTER_AREA)
        outside = cv2.filter2D(1.0 - ins, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        r = kernel.shape[0] // 2
        mask = outside < OUTSIDE_MAX
        mask[:r, :] = False
        mask[-r:, :] = False
        mask[:, :r] = False
        mask[:, -r:] = False
        return blurred, H, mask

    def by_corner(self, corners_px: np.ndarray, H: np.ndarray, mask: np.ndarray, grad):
        """How the blurred pattern at each masked pixel changes per px of each corner
        coordinate, (n, 8): its gradient grad ((n, 2), per image px) along the motion of the
        pattern point there. The point moves with the homography's entries (analytically) and
        they with the corners (by differences: the 8 corner coordinates, 8 tiny solves)."""
        pts = self.centres[:, mask]  # (3, n), supersampled patch px
        u = np.linalg.solve(H, pts)
        u /= u[2]
        w = H[2] @ u
        gx, gy = grad[:, 0] / w, grad[:, 1] / w
        x, y = pts[0], pts[1]
        # d(point) / d(H's 9 entries, row by row), dotted with the gradient: (n, 9)
        along = np.empty((pts.shape[1], 9))
        along[:, 0:3] = (gx * u).T
        along[:, 3:6] = (gy * u).T
        along[:, 6:9] = (-(gx * x + gy * y) * u).T
        eps = 1e-3
        base = H / H[2, 2]
        dH = np.empty((9, 8))
        flat = np.asarray(corners_px, dtype=np.float64).reshape(-1)
        for k in range(8):
            c = flat.copy()
            c[k] += eps
            Hk = _homography(c.reshape(4, 2), self.modules, self.box)
            dH[:, k] = ((Hk / Hk[2, 2] - base) / eps).reshape(-1)
        return along @ dH / SUPER


def fit_pattern(
    gray: np.ndarray,
    corners_px: np.ndarray,
    template: np.ndarray,
    psf_cov_px2: np.ndarray,
    max_move_px: float,
    rigid: bool = False,
    looks: int = MAX_ITERATIONS,
    first_match: float = -1.0,
) -> PatternFit | None:
    """The marker's corners fitted with its pattern under a fitted blur, from corners_px (the
    edge or detector corners; psf_cov_px2 the blur's guess, blur_estimate's); None when the
    marker is too near the frame's border, the fit does not converge, or it moves a corner more
    than max_move_px. Two descents: the second without the pixels the first cannot explain (a
    cable across the marker). rigid: the corners keep their shape (a marker held where it was
    seen: worker.measure); looks: at most this many looks at the pixels a descent;
    first_match: None at once if the pixels correlate less with the pattern where it starts
    (a marker held where it was, which has gone: one look, not a descent). The blur's
    guess is bounded to a module's sigma (a flat patch where a marker was guesses it endless)."""
    c0 = np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
    modules = round(template.shape[0] / TEXELS) - 2 * QUIET_MODULES
    sides = np.linalg.norm(c0 - np.roll(c0, -1, axis=0), axis=1)
    if not np.all(np.isfinite(c0)) or sides.min() < MIN_SIDE_PX:
        return None  # collapsed or no number: nothing to fit
    side = float(sides.mean())
    values, vectors = np.linalg.eigh(np.asarray(psf_cov_px2, dtype=np.float64))
    values = np.clip(values, 0.05, (side / modules) ** 2)
    psf_cov_px2 = (vectors * values) @ vectors.T
    psf = _psf_params(psf_cov_px2 + 0.5 * np.eye(2))  # a little wider: a wider basin
    longest = float(np.linalg.eigvalsh(psf_cov_px2).max())
    # the quiet zone and half a module, and past it twice the kernel's reach (3 sigma): the
    # patch's rim, a kernel's radius wide, is not fitted, and the quiet zone must be. (The
    # quiet zone and one reach put the pairs of one murky scene's camera 21 mm out in depth.)
    reach = side / modules * (QUIET_MODULES + 0.5) + 6.0 * math.sqrt(longest) + 4.0
    x0, y0 = math.floor(c0[:, 0].min() - reach), math.floor(c0[:, 1].min() - reach)
    x1, y1 = math.ceil(c0[:, 0].max() + reach), math.ceil(c0[:, 1].max() + reach)
    h, w = gray.shape[:2]
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        return None
    # A marker larger than MAX_SIDE_PX is fitted in its patch shrunk to that: the cost goes with
    # the patch's area (a 300 px marker had taken 0.6 s), and a module of 10 px is plenty.
    patch = gray[y0:y1, x0:x1]
    size = (x1 - x0, y1 - y0)
    shrunk = tuple(max(8, round(n * min(1.0, MAX_SIDE_PX / side))) for n in size)
    scale = np.array([shrunk[0] / size[0], shrunk[1] / size[1]])  # each axis's, as resized
    shrink = float(np.sqrt(scale[0] * scale[1]))
    if shrunk != size:
        patch = cv2.resize(patch, shrunk, interpolation=cv2.INTER_AREA)
        psf = _psf_params(psf_cov_px2 * np.outer(scale, scale) + 0.5 * np.eye(2))
    else:
        scale[:], shrink = 1.0, 1.0
    start = (c0 - (x0, y0) + 0.5) * scale - 0.5  # in the patch's pixels
    model = _Model(patch, template, modules, (0, 0), (patch.shape[1], patch.shape[0]))
    model.module_px = side * shrink / modules
    try:
        fit = first = _descend(model, start, psf, None, None, rigid, looks, first_match)
        if first is not None and first.converged:
            fit = _without_outliers(model, first, rigid, looks)
    except (np.linalg.LinAlgError, ValueError, ZeroDivisionError, cv2.error):
        return None  # a degenerate quad (three corners in a line): its homography has no inverse
    if fit is None or not fit.converged:
        return None
    corners = (fit.corners + 0.5) / scale - 0.5 + (x0, y0)
    if not np.all(np.isfinite(corners)) or not np.all(np.isfinite(fit.psf)):
        return None
    if np.linalg.norm(corners - c0, axis=1).max() > max_move_px:
        return None
    _kernel, cov = _psf(fit.psf)
    short, long = np.sqrt(np.linalg.eigvalsh(cov)) / (side * shrink / modules)  # in modules
    if long > PSF_MAX_MODULES or short > PSF_SHORT_MAX_MODULES:
        return None  # blurred past reading, or soft every way: the corners would be a guess
    lo, scale = fit.coef
    return PatternFit(
        corners,
        cov / np.outer(scale, scale),
        (lo, lo + scale),
        fit.sigma,
        fit.pixels,
        fit.iterations,
        True,
        fit.match,
    )


def _without_outliers(model: _Model, first: _Descent, rigid: bool, looks: int) -> _Descent:
    """The fit again, from where the first ended, without the pixels the pattern does not
    explain (a cable, a glint: past OUTLIER_SIGMAS, and a pixel round them), which Huber's
    weights only bound (a cable across a 55 px marker under blur had pulled its fit 4 % wide);
    the first fit itself when that leaves out under REFIT_SHARE of its pixels (a clean marker:
    the same corners to 0.003 px at 0-15 px of blur, and a third of the cost saved). The
    pixels stay those of the first guess of the blur: leaving out those the fitted blur lets
    see past the quiet zone cost the outer edges their white side, and one murky scene's
    camera read 21 mm out in depth for it."""
    far = np.zeros(model.size[::-1], dtype=bool)
    far[first.mask] = np.abs(first.r) > OUTLIER_SIGMAS * first.sigma
    far = cv2.dilate(far.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    mask = first.mask & ~far
    if mask.sum() >= (1.0 - REFIT_SHARE) * first.pixels:
        return first
    return _descend(model, first.corners, first.psf, mask, first.sigma, rigid, looks) or first


@dataclass
class _Descent:
    corners: np.ndarray
    psf: np.ndarray
    converged: bool
    iterations: int
    coef: tuple[float, float]  # black level, white minus black
    mask: np.ndarray  # the pixels fitted
    r: np.ndarray  # their residuals at the end
    sigma: float
    pixels: int
    match: float


def _bounded(psf: np.ndarray, model: _Model) -> np.ndarray:
    """PSF parameters kept to a sigma of 0.2 px to 1.5 of the patch's modules either way and a
    correlation within 0.95: a descent over a flat patch had grown it from 2 to 35 px."""
    top = math.log((1.5 * model.module_px) ** 2)
    out = psf.copy()
    out[:2] = np.clip(out[:2], math.log(0.04), top)
    out[2] = float(np.clip(out[2], -math.atanh(0.95), math.atanh(0.95)))
    return out


def _similarity(corners: np.ndarray) -> np.ndarray:
    """(8, 4): how the corners move per unit of a shift in x and y, a turn (radians) and a
    scaling about their centre."""
    d = corners - corners.mean(axis=0)
    out = np.zeros((4, 2, 4))
    out[:, 0, 0] = 1.0
    out[:, 1, 1] = 1.0
    out[:, 0, 2], out[:, 1, 2] = -d[:, 1], d[:, 0]
    out[:, :, 3] = d
    return out.reshape(8, 4)


def _descend(
    model: _Model,
    corners: np.ndarray,
    psf: np.ndarray,
    mask: np.ndarray | None,
    sigma: float | None,
    rigid: bool = False,
    looks: int = MAX_ITERATIONS,
    first_match: float = -1.0,
) -> _Descent | None:
    """Levenberg-Marquardt from corners and psf over the mask's pixels (None: those the first
    look can fit on), Huber-weighted at HUBER_K times sigma (None: the first look's robust
    sigma); None when too few pixels are left. rigid: the corners move only as a whole
    (shift, turn and scale), their shape kept."""
    damping = 1e-3
    converged = False
    iterations = 0
    best = None  # the last accepted point: corners, psf, cost, J, r, weights
    for iterations in range(1, looks + 1):  # noqa: B007 (read after the loop)
        kernel, _cov = _psf(psf)
        blurred, H, usable = model.render(corners, kernel, usable=mask is None)
        if mask is None:
            mask = usable
        n = int(mask.sum())
        if n < 50:
            return None
        b = blurred[mask].astype(np.float64)
        obs = model.observed[mask]
        A = np.column_stack([np.ones(n), b])
        coef = np.linalg.lstsq(A, obs, rcond=None)[0]
        r = obs - A @ coef  # observed - model
        if sigma is None:
            sigma = 1.4826 * float(np.median(np.abs(r))) + 1e-6
        a = np.abs(r)
        edge = HUBER_K * sigma
        cost = float(np.sum(np.where(a <= edge, 0.5 * r * r, edge * (a - 0.5 * edge))))
        if best is not None and cost > best[2]:
            damping *= 4.0  # the step made it worse: back, and damp harder
            if damping > 1e3:  # no step does better: the best point is the minimum
                corners, psf, r, coef = best[0], best[1], best[4], best[6]
                converged = True
                break
            step = _solve(best[3], best[4], best[5], damping, best[7])
            corners, psf = best[0] + step[:8].reshape(4, 2), _bounded(best[1] + step[8:11], model)
            continue
        wgt = np.minimum(1.0, edge / np.maximum(a, 1e-12))
        scale = float(coef[1])
        match = float(np.corrcoef(obs, b)[0, 1]) if b.std() > 0 and obs.std() > 0 else 0.0
        if best is None and match < first_match:
            return None
        # d residual / d corner: the blurred pattern's gradient along the motion of its points
        gy, gx = np.gradient(blurred.astype(np.float64))
        grad = np.stack([gx[mask], gy[mask]], axis=1)  # (n, 2)
        basis = _similarity(corners) if rigid else None
        k = 8 if basis is None else basis.shape[1]
        J = np.empty((n, k + 5))
        by_corner = scale * model.by_corner(corners, H / H[2, 2], mask, grad)
        J[:, :k] = by_corner if basis is None else by_corner @ basis
        # d residual / d PSF: a Gaussian blur's derivative by its covariance is half the
        # blurred image's second derivatives (the heat equation), so no more convolutions
        gyy, gyx = np.gradient(gy)
        gxy, gxx = np.gradient(gx)
        d_sxx, d_syy, d_sxy = 0.5 * gxx[mask], 0.5 * gyy[mask], 0.5 * (gxy + gyx)[mask]
        sxx, syy = math.exp(psf[0]), math.exp(psf[1])
        t = math.tanh(psf[2])
        root = math.sqrt(sxx * syy)
        J[:, k] = -scale * (d_sxx * sxx + d_sxy * 0.5 * t * root)
        J[:, k + 1] = -scale * (d_syy * syy + d_sxy * 0.5 * t * root)
        J[:, k + 2] = -scale * d_sxy * (1.0 - t * t) * root
        J[:, k + 3] = -1.0  # the levels, solved anew each look but coupled to the rest
        J[:, k + 4] = -b
        gain = best[2] - cost if best is not None else math.inf
        best = (corners.copy(), psf.copy(), cost, J, r, wgt, coef, basis)
        if gain < 1e-6 * cost:
            converged = True
            break
        step = _solve(J, r, wgt, damping, basis)
        damping = max(damping / 4.0, 1e-6)
        corners, psf = corners + step[:8].reshape(4, 2), _bounded(psf + step[8:11], model)
        if float(np.abs(step[:8]).max()) < SETTLED_PX:
            converged = True
            break
    if best is None:
        return None
    return _Descent(
        corners,
        psf,
        converged,
        iterations,
        (float(coef[0]), float(coef[1])),
        mask,
        r,
        float(sigma),
        n,
        match,
    )


def _solve(
    J: np.ndarray, r: np.ndarray, wgt: np.ndarray, damping: float, basis: np.ndarray | None
) -> np.ndarray:
    """The damped Gauss-Newton step for residuals r (observed - model), J their derivatives
    by the parameters, weights wgt, as 8 corner coordinates, 3 PSF parameters and the 2 levels
    (basis: the corners' motion per parameter of a rigid fit, J's first columns); each move
    bounded (a px, a factor of two of the PSF)."""
    JtW = J.T * wgt
    A = JtW @ J
    A = A + damping * np.diag(np.diag(A)) + 1e-9 * np.eye(A.shape[0])
    step = -np.linalg.solve(A, JtW @ r)
    if basis is not None:
        k = basis.shape[1]
        step = np.concatenate([basis @ step[:k], step[k:]])
    step[:8] = np.clip(step[:8], -1.0, 1.0)
    step[8:11] = np.clip(step[8:11], -0.7, 0.7)
    return step
