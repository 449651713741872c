"""A pose from an exported pvbench model with onnxruntime, numpy and OpenCV only (no pvbench, no torch).

usage: python onnx_pose.py MODEL.onnx IMAGE.png fx,fy,cx,cy
Voting is a least-squares intersection of every mask pixel's rays (pvbench votes with RANSAC).
"""
import json, sys
import cv2, numpy as np, onnxruntime as ort

session = ort.InferenceSession(sys.argv[1], providers=["CPUExecutionProvider"])
meta = json.loads(session.get_modelmeta().custom_metadata_map["pvbench"])
spec, obj = meta["meta"]["input"], meta["meta"]["objects"][0]["id"]
kp3d, diameter = np.array(meta["keypoints_3d"][str(obj)]), meta["diameters"][str(obj)]
rgb = cv2.cvtColor(cv2.imread(sys.argv[2]), cv2.COLOR_BGR2RGB)
fx, fy, cx, cy = map(float, sys.argv[3].split(","))
K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])

def keypoints(affine, size):  # warp the image by the 2x3 affine, run the network, vote; keypoints in the image
    x = cv2.warpAffine(rgb, affine, size, flags=cv2.INTER_LINEAR).astype(np.float32) / 255
    x = ((x - spec["mean"]) / spec["std"]).transpose(2, 0, 1)[None].astype(np.float32)
    seg, vertex = session.run(["seg", "vertex"], {"image": x})[:2]
    ys, xs = np.nonzero(seg[0, 1] > seg[0, 0])
    out = []
    for k in range(len(kp3d)):  # the point nearest to every pixel's ray: sum (I - v v^T) (q - p) = 0
        v = vertex[0, 2 * k : 2 * k + 2][:, ys, xs].T
        v /= np.linalg.norm(v, axis=1, keepdims=True) + 1e-9
        P = np.eye(2) - v[:, :, None] * v[:, None, :]
        out.append(np.linalg.solve(P.sum(0), (P @ np.stack([xs, ys], 1)[:, :, None]).sum(0))[:, 0])
    return cv2.transform(np.array(out)[None], cv2.invertAffineTransform(affine))[0]

s = spec["input_scale"]  # first pass: the whole image at the training scale, padded to a multiple of 8
size = tuple(int(np.ceil(v * s / 8) * 8) for v in (rgb.shape[1], rgb.shape[0]))
kp = keypoints(np.array([[s, 0, 0], [0, s, 0]]), size)
if meta["pipeline"] == "two-stage":  # second pass: a crop where the object spans object_fraction of the side
    _, _, t = cv2.solvePnP(kp3d, kp, K, None, flags=cv2.SOLVEPNP_EPNP)
    crop = meta["object_crop"]
    z = crop["size"] * crop["object_fraction"] / (fx * diameter / float(t[2, 0]))
    kp = keypoints(np.array([[z, 0, crop["size"] / 2 - z * kp[0, 0]], [0, z, crop["size"] / 2 - z * kp[0, 1]]]),
                   (crop["size"], crop["size"]))
ok, r, t = cv2.solvePnP(kp3d, kp, K, None, flags=cv2.SOLVEPNP_EPNP)
print(json.dumps({"object": meta["meta"]["objects"][0]["name"], "R": cv2.Rodrigues(r)[0].tolist(),
                  "t_m": t[:, 0].tolist(), "keypoints_px": kp.tolist()}))
