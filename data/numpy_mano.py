"""MANO forward (linear blend skinning) in numpy, written from smplx's lbs.py, float64.

Used by the sample and fixture scripts to pose the stand-in hand, so that the facts the
Rust tests check come from an independent implementation.
"""

import numpy as np


def rodrigues(r):
    r = np.asarray(r, dtype=np.float64)
    angle = np.linalg.norm(r)
    if angle < 1e-12:
        return np.eye(3)
    k = r / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def axis_angle(R):
    """Inverse of rodrigues (scipy's, robust up to and at pi)."""
    from scipy.spatial.transform import Rotation
    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_rotvec()


class Mano:
    def __init__(self, model, parents, tips, v_template=None):
        self.v_template = np.asarray(model["v_template"] if v_template is None else v_template, dtype=np.float64)
        self.shapedirs = np.asarray(model["shapedirs"], dtype=np.float64)
        self.posedirs = np.asarray(model["posedirs"], dtype=np.float64).reshape(-1, 135)
        J = model["J_regressor"]
        self.J_regressor = np.asarray(J.toarray() if hasattr(J, "toarray") else J, dtype=np.float64)
        self.weights = np.asarray(model["weights"], dtype=np.float64)
        self.hands_components = np.asarray(model["hands_components"], dtype=np.float64)
        self.hands_mean = np.asarray(model["hands_mean"], dtype=np.float64)
        self.parents = parents
        self.tips = list(tips)

    def rest_joints(self, betas):
        return self.J_regressor @ (self.v_template + self.shapedirs @ np.asarray(betas, dtype=np.float64))

    def forward(self, betas, global_orient, hand_pose, transl, flat_hand_mean, n_comps=None):
        """Returns (vertices V×3, joints 21×3)."""
        hand_pose = np.asarray(hand_pose, dtype=np.float64)
        if n_comps is not None:
            hand_pose = hand_pose @ self.hands_components[:n_comps]
        full_pose = np.concatenate([np.asarray(global_orient, dtype=np.float64),
                                    hand_pose + (0 if flat_hand_mean else self.hands_mean)])
        v_shaped = self.v_template + self.shapedirs @ np.asarray(betas, dtype=np.float64)
        J = self.J_regressor @ v_shaped
        R = np.stack([rodrigues(full_pose[3 * i:3 * i + 3]) for i in range(16)])
        pose_feature = (R[1:] - np.eye(3)).reshape(-1)
        v_posed = v_shaped + (self.posedirs @ pose_feature).reshape(-1, 3)
        G = np.zeros((16, 4, 4))
        for i in range(16):
            local = np.eye(4)
            local[:3, :3] = R[i]
            local[:3, 3] = J[i] - (J[self.parents[i]] if i > 0 else 0)
            G[i] = local if i == 0 else G[self.parents[i]] @ local
        joints = G[:, :3, 3].copy()
        A = G.copy()
        A[:, :3, 3] -= np.einsum("jab,jb->ja", G[:, :3, :3], J)
        T = np.einsum("vj,jab->vab", self.weights, A)
        verts = np.einsum("vab,vb->va", T[:, :3, :3], v_posed) + T[:, :3, 3]
        joints = np.concatenate([joints, verts[self.tips]])
        transl = np.asarray(transl, dtype=np.float64)
        return verts + transl, joints + transl
