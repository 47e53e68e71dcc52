"""Low-polygon ellipsoid and capsule meshes, generated in memory.

Drake tessellates its primitive Ellipsoid and Capsule finely; the mannequin's ~60 primitives then
cost ~25 ms a frame in the software (llvmpipe) renderer whatever the resolution. These meshes,
with smooth vertex normals, look the same at filming distances for a tenth of the triangles.
"""

from __future__ import annotations

import numpy as np
from pydrake.common import MemoryFile
from pydrake.geometry import InMemoryMesh, Mesh


def _obj_text(vertices: np.ndarray, normals: np.ndarray, faces: list[tuple[int, int, int]]) -> str:
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices]
    lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in normals]
    lines += [f"f {a + 1}//{a + 1} {b + 1}//{b + 1} {c + 1}//{c + 1}" for a, b, c in faces]
    return "\n".join(lines) + "\n"


def _revolve(profile: list[tuple[float, float, float, float]], segments: int):
    """Surface of revolution about z from (radius, z, normal_r, normal_z) rings, poles included."""
    vertices, normals, faces = [], [], []
    for r, z, nr, nz in profile:
        for k in range(segments):
            a = 2 * np.pi * k / segments
            vertices.append((r * np.cos(a), r * np.sin(a), z))
            normals.append((nr * np.cos(a), nr * np.sin(a), nz))
    for i in range(len(profile) - 1):
        for k in range(segments):
            a, b = i * segments + k, i * segments + (k + 1) % segments
            c, d = a + segments, b + segments
            faces += [(a, d, b), (a, c, d)]  # counter-clockwise seen from outside (z decreasing rings)
    return np.array(vertices), np.array(normals), faces


def ellipsoid_mesh(rx: float, ry: float, rz: float, name: str, segments: int = 16, rings: int = 10) -> Mesh:
    """An ellipsoid with semi-axes (rx, ry, rz) about its centre."""
    profile = []
    for i in range(rings + 1):
        phi = np.pi * i / rings  # from the top pole down
        profile.append((np.sin(phi), np.cos(phi), np.sin(phi), np.cos(phi)))
    v, n, f = _revolve(profile, segments)
    radii = np.array([rx, ry, rz])
    # Normals of a scaled sphere scale by the inverse radii.
    n = n / radii
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return Mesh(InMemoryMesh(mesh_file=MemoryFile(_obj_text(v * radii, n, f), ".obj", name)))


def capsule_mesh(radius: float, length: float, name: str, segments: int = 12, cap_rings: int = 4) -> Mesh:
    """A capsule along z: a cylinder of ``length`` between two hemispheres (like drake's Capsule)."""
    profile = []
    for i in range(cap_rings + 1):
        phi = 0.5 * np.pi * i / cap_rings
        profile.append((radius * np.sin(phi), 0.5 * length + radius * np.cos(phi), np.sin(phi), np.cos(phi)))
    for i in range(cap_rings + 1):
        phi = 0.5 * np.pi + 0.5 * np.pi * i / cap_rings
        profile.append((radius * np.sin(phi), -0.5 * length + radius * np.cos(phi), np.sin(phi), np.cos(phi)))
    v, n, f = _revolve(profile, segments)
    return Mesh(InMemoryMesh(mesh_file=MemoryFile(_obj_text(v, n, f), ".obj", name)))
