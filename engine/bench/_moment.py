"""Photos of one moment, synthesised: each ``dev`` ground-truth face seen by a stereo pair.

The only real photos of one moment we have are james's pair. To measure what comparing such photos
with each other does (``FitOptions.same_moment``) on more than one face, the
bench renders each of the 12 ``dev`` ground-truth meshes (their own topology and colours, not the
model's) as two photos of one instant: cameras 48° apart as james's (yaw ±24°), 768×1024, a 3,200 px
focal length at 1 m, one light fixed to the face, Phong, sensor noise. Optionally the lower face
carries a **beard**: its albedo darkened and speckled vertex by vertex (the lips left bare), which
the colour model, built from the scans, has no component for — the case of james's stubble, made
plain. Every face's draws are seeded by its number, so the set is the same on every run.
"""

from __future__ import annotations

import numpy as np

from ._sets import Photo

#: Each camera's yaw (rad) from the face's front: 48° apart, as james's stereo pair.
YAWS = (0.42, -0.42)
WIDTH, HEIGHT, FOCAL_PX, DISTANCE_MM = 768, 1024, 3200.0, 1000.0
#: Towards the light in the face's frame (upper right, in front).
LIGHT = np.array([0.35, 0.4, 1.0]) / np.linalg.norm([0.35, 0.4, 1.0])
NOISE = 2.0 / 255.0


def beard_mask(vertices: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """The ground truth's lower face below the nose, inside the jaw's width, without the lips."""
    nose = landmarks[33]
    half_width = 0.45 * abs(landmarks[0, 0] - landmarks[16, 0])
    low = (vertices[:, 1] < nose[1] - 4.0) & (np.abs(vertices[:, 0] - nose[0]) < half_width)
    mouth = landmarks[48:68]
    radii = np.array([np.ptp(mouth[:12, 0]) / 2 + 2.0, np.ptp(mouth[:, 1]) / 2 + 2.0])
    lips = np.linalg.norm((vertices - mouth.mean(0))[:, :2] / radii, axis=1) < 1.0
    return low & ~lips


def render_moment(photo: Photo, beard: bool) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The two photos (uint8 RGB) of ``photo``'s ground-truth face and its 68 landmarks in each (the
    ground truth's landmark vertices projected, the 3D convention of the sets' ``.pts``)."""
    import trimesh

    from engine.io import read_landmarks3d
    from engine.objective import euler_matrices
    from engine.render import Camera, Light, render

    mesh = trimesh.load(photo.gt_mesh, process=False)
    vertices = np.asarray(mesh.vertices, np.float64)
    colours = np.asarray(mesh.visual.vertex_colors[:, :3], np.float64) / 255.0
    landmarks = read_landmarks3d(photo.gt_landmarks)
    seed = int("".join(c for c in photo.face if c.isdigit()) or 0)
    rng = np.random.default_rng(1000 + seed)
    if beard:
        mask = beard_mask(vertices, landmarks)
        colours[mask] *= (0.25 + 0.45 * rng.random(int(mask.sum())))[:, None]
    images, marks = [], []
    for k, yaw in enumerate(YAWS):
        R = euler_matrices(np.array([0.03, yaw, 0.0])) @ np.diag([1.0, -1.0, -1.0])
        t = np.array([0.0, 0.0, DISTANCE_MM]) - R @ landmarks[30]
        cam = Camera(R, t, FOCAL_PX, (WIDTH - 1) / 2, (HEIGHT - 1) / 2, WIDTH, HEIGHT)
        uv = cam.project(landmarks)                      # the landmarks' box in the middle of the photo
        t[:2] -= ((uv.min(0) + uv.max(0)) / 2 - [cam.cx, cam.cy]) * (cam.to_camera(landmarks[30:31])[0, 2] / FOCAL_PX)
        cam = Camera(R, t, FOCAL_PX, (WIDTH - 1) / 2, (HEIGHT - 1) / 2, WIDTH, HEIGHT)
        light = Light(direction=R @ LIGHT, ambient=[0.45, 0.45, 0.45], diffuse=[0.55, 0.55, 0.55],
                      specular=0.05, shininess=18.0)
        background = rng.random((HEIGHT, WIDTH, 3)) * 0.5 + 0.2
        image = render(vertices, colours, mesh.faces, cam, light, background=background).image
        image = image + NOISE * rng.standard_normal(image.shape)
        images.append(np.round(np.clip(image, 0, 1) * 255).astype(np.uint8))
        marks.append(cam.project(landmarks))
    return images, marks
