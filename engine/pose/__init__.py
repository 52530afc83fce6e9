"""The initial estimate of a fit: pose, focal and shape from 2D landmarks, light and colour at it.

* :func:`estimate_pose` — perspective pose by ``cv2.solvePnP`` of the model's 68 landmark vertices
  (mean shape, or a given shape) against the 2D landmarks, with a 1-D search over the focal length
  when it is unknown (golden-section refinement of a log-spaced scan of the reprojection error).
* :func:`fit_shape_to_landmarks` — the linear landmark-only shape fit (like eos): for a fixed
  camera the perspective constraints ``f·X_c − (u − c_x)·Z_c = 0`` are linear in ``α``; solved with
  the Gaussian prior as Tikhonov term.
* :func:`landmark_rows` — those constraints as weighted linear rows, for fits that stack them.
* :func:`default_camera` — the photo-only setting's start: a frontal face centred in the image.
* :func:`fit_landmarks` — the MAP pose, focal and shape under the landmarks' noise model (the fit's start);
  :func:`fit_landmarks_jointly` — one identity from several photos' landmarks.
* :func:`search_pose` — photo only: a batched grid search of the pose from the default camera.
* :func:`initial_light`, :func:`initial_colour` — the light's least squares and the colour's MAP at the start.
"""

from ._colour import colour_map, initial_colour
from ._contour import ContourRows
from ._joint_landmark_fit import PhotoLandmarks, fit_landmarks_jointly
from ._landmark_fit import FOCAL_PRIOR_LOG_SD, FOCAL_PRIOR_MM, LandmarkFit, fit_landmarks, focal_prior
from ._light import initial_light
from ._refine_kernel import preload as preload_kernels
from ._pnp import default_camera, estimate_pose, fit_shape_to_landmarks, landmark_rows, reprojection_error
from ._search import search_pose

__all__ = ["estimate_pose", "fit_shape_to_landmarks", "landmark_rows", "default_camera", "reprojection_error",
           "fit_landmarks", "focal_prior", "LandmarkFit", "FOCAL_PRIOR_MM", "FOCAL_PRIOR_LOG_SD",
           "fit_landmarks_jointly", "PhotoLandmarks", "ContourRows", "search_pose", "initial_light",
           "initial_colour", "colour_map", "preload_kernels"]
