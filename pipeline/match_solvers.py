"""The coefficients of an image matched to the light field morphable model (the seed paper's section 4, step 3): the
prototypes' weights c from the image's shape S_novel ~ sum c_i S_i and b from its texture T_novel ~ sum b_i T_i at
its view (equation 5), with sum c_i = sum b_i = 1 (a combination of prototypes around their mean): ridge-regularised
least squares (`affine_solve`, solver "linear"), the MAP estimate in the principal components (`pca_solve`, "pca"),
and the texture refined by Levenberg-Marquardt on equation 4 (`refine_texture`, "lm")."""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.model import LightFieldModel
from pipeline.warp import flow_map, invert_flow, sample

RIDGE = 1e-3  # "linear": Tikhonov weight relative to the mean squared singular value
# "pca": the residual noise per element the prior is weighed against: the flow's error on a sim head between
# neighbouring cameras is ~0.5 px (bench/flow.py: DIS 0.61 px mean), a texture's ~0.02 (sensor noise plus warping)
SHAPE_NOISE_PX = 0.5
TEXTURE_NOISE = 0.02


def affine_solve(basis: np.ndarray, target: np.ndarray, ridge: float) -> np.ndarray:
    """Weights w (sum 1) minimising ||basis^T w - target||^2 + ridge * ||w - mean||^2 * scale; basis (n, P)."""
    n = basis.shape[0]
    mean = basis.mean(axis=0)
    deviations = basis - mean  # (n, P)
    gram = deviations @ deviations.T
    scale = np.trace(gram) / n
    rhs = deviations @ (target - mean)
    alpha = np.linalg.solve(gram + ridge * scale * np.eye(n), rhs)
    alpha -= alpha.mean()
    return 1.0 / n + alpha


def pca_solve(
    basis: np.ndarray, target: np.ndarray, mixing: np.ndarray, eigenvalues: np.ndarray, noise_variance: float
) -> np.ndarray:
    """Weights (sum 1) whose deviation from the mean lies in the span of the principal components: the MAP
    estimate with residual noise of variance `noise_variance` per element and a Gaussian prior on each component's
    coefficient of variance eigenvalue / n (the prototypes' spread along it). basis (n, P); mixing (n, k)."""
    n = basis.shape[0]
    mean = basis.mean(axis=0)
    components = mixing.T @ (basis - mean)  # (k, P): the unit components' entries at this view's pixels
    normal = components @ components.T / noise_variance + np.diag(n / np.maximum(eigenvalues, 1e-12))
    beta = np.linalg.solve(normal, components @ (target - mean) / noise_variance)
    alpha = mixing @ beta
    alpha -= alpha.mean()
    return 1.0 / n + alpha


def refine_texture(
    model: LightFieldModel, index: int, novel: np.ndarray, novel_mask: np.ndarray, b: np.ndarray, c: np.ndarray
) -> np.ndarray:
    """Levenberg-Marquardt on equation 4 over b with c fixed: residual = synthesised view - image inside both
    silhouettes, in the image's frame. The synthesised view is linear in b (the warp by sum c_i S_i is fixed), so
    the Jacobian is the prototypes' textures warped into the image's frame."""
    from scipy.optimize import least_squares

    mapping = flow_map(invert_flow(model.view_shape(index, c)))
    support = sample(np.asarray(model.average_mask[index], np.float32), mapping) > 0.5
    region = support & novel_mask
    if region.sum() < 50:
        return b
    # the prototypes' textures at the mapped points of the region (inside the average's silhouette, so inside its
    # box: only that part of the textures is read and converted)
    y0, y1, x0, x1 = model.view_box(index)
    textures = np.asarray(model.textures[index, :, y0:y1, x0:x1], np.float32)
    points = (mapping[region] - np.array([x0, y0], np.float32)).reshape(-1, 1, 2)
    warped = np.stack([cv2.remap(t, points, None, cv2.INTER_LINEAR).reshape(-1) for t in textures])  # (n, P)
    target = novel[region].ravel()
    n = len(b)
    mean = warped.mean(axis=0)
    deviations = warped - mean  # rows sum to zero: the Jacobian of the residual with respect to alpha
    gram = deviations @ deviations.T
    prior = RIDGE * np.trace(gram) / n
    # The residual is linear in alpha, so its squared norm equals that of the n-row reduced residual
    # L^T alpha - L^-1 J^T r0 (J^T J + prior = L L^T) plus a constant: LM runs on the reduced form, same minimiser.
    normal = gram + prior * np.eye(n)
    lower = np.linalg.cholesky(normal)
    reduced_target = np.linalg.solve(lower, deviations @ (target - mean))

    def residuals(alpha: np.ndarray) -> np.ndarray:
        return lower.T @ alpha - reduced_target

    solution = least_squares(residuals, b - 1.0 / n, jac=lambda _: lower.T, method="lm", max_nfev=20)
    alpha = solution.x - solution.x.mean()
    return 1.0 / n + alpha
