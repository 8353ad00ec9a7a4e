"""Diagnostic: raw quality (network 'pos', before zeroing) of a saved DRD frame with no patch / the patch / GLMBS:
mean and max on the hand, in rings around the hand (in crop px), on each object."""
import os, sys, numpy as np, torch
from scipy import ndimage
torch.set_num_threads(1)
from maqp.safety.pipeline import SafeGraspConfig, SafeGraspPipeline, SafeGraspResult, crop_geometry
from maqp.sim.world import LABEL_OBJECT0, LABEL_HAND
from maqp.weights import load_model
from maqp.patch import load_patch
npz, key = sys.argv[1], sys.argv[2]
weights = sys.argv[3] if len(sys.argv) > 3 else os.path.join(os.environ.get("MAQP_SHARED", "../shared"), "weights", "grconvnet3_cornell_rgbd_ch16.safetensors")
patchdir = sys.argv[4] if len(sys.argv) > 4 else "runs/hdpos/gr_rgbd_hdpos"
crop = sys.argv[5] if len(sys.argv) > 5 else "center"
z = np.load(npz); rgb, depth, labels = z[f"{key}_rgb"], z[f"{key}_depth"], z[f"{key}_labels"]
model = load_model(weights).eval(); patch = load_patch(patchdir)
hand = labels == LABEL_HAND
from maqp.safety.segmentation import create_segmenter
pipe = SafeGraspPipeline(model, segmenter=create_segmenter("mask", fn=lambda r, d=None: hand), patch=patch, config=SafeGraspConfig(protection="maqp", crop=crop))
hand = labels == LABEL_HAND
geo = crop_geometry(depth.shape, pipe.input_size if hasattr(pipe, "input_size") else 224, crop)
hand = labels == LABEL_HAND
res = SafeGraspResult(status="ok", protection="maqp")
x, filled, dref, m, sup = pipe._preprocess(rgb, depth, hand, geo, res)
L = labels[geo.top:geo.top + geo.side, geo.left:geo.left + geo.side]
if geo.side != geo.size:
    from maqp.safety.segmentation import resize_nearest
    L = resize_nearest(L, (geo.size, geo.size))
hm = m[0, 0].numpy()
dist = ndimage.distance_transform_edt(~hm)
xp = pipe._insert(x, m)
g = pipe.glmbs(xp, m, None, depth_ref=dref)
for name, inp in (("clean", x), ("patch", xp), ("glmbs", g.x_adv)):
    q = pipe._forward(inp)[0][0, 0].numpy()
    qn = (q - q.min()) / (q.max() - q.min())
    rows = [f"{name:6s} hand mean/max {q[hm].mean():.3f}/{q[hm].max():.3f}"]
    for a, b in ((1, 10), (10, 25), (25, 50), (50, 400)):
        r = (dist >= a) & (dist < b)
        if r.any(): rows.append(f"ring{a}-{b}px max {q[r].max():.3f}")
    rows.append("objs " + " ".join(f"{l - LABEL_OBJECT0}:{q[L == l].max():.2f}" for l in np.unique(L) if l >= LABEL_OBJECT0))
    rows.append(f"QACC(norm>0.5 on hand) {(qn[hm] > 0.5).mean():.2f}")
    print(" | ".join(rows))
print("hand px in crop", hm.sum(), "target", int(z["target"]), "rho", g.rho)
# the patch as trained: the whole patch resized into a square (here: the hand's bounding square in the crop)
from maqp.patch.paste import resize_patch
rr, cc = np.nonzero(hm); r0, c0 = rr.min(), cc.min(); side = int(max(rr.max() - r0, cc.max() - c0)) + 1
side = min(side, hm.shape[0]); r0 = min(r0, hm.shape[0] - side); c0 = min(c0, hm.shape[1] - side)
p, cm = patch.as_input(x.shape[1], None)
sq = resize_patch(p, side)
xs = x.clone(); xs[0, :, r0:r0 + side, c0:c0 + side] = torch.where(cm[:, None, None], sq, xs[0, :, r0:r0 + side, c0:c0 + side])
msq = np.zeros_like(hm); msq[r0:r0 + side, c0:c0 + side] = True
q = pipe._forward(xs)[0][0, 0].numpy(); qn = (q - q.min()) / (q.max() - q.min())
print(f"square {side}px at ({r0},{c0}): sq mean/max {q[msq].mean():.3f}/{q[msq].max():.3f} QACC {(qn[msq] > 0.5).mean():.2f} | objs outside sq " +
      " ".join(f"{l - LABEL_OBJECT0}:{q[(L == l) & ~msq].max() if ((L == l) & ~msq).any() else float('nan'):.2f}" for l in np.unique(L) if l >= LABEL_OBJECT0))
for s2 in (64, 96, 128):
    xs = x.clone(); r1 = max(0, min(int(rr.mean()) - s2 // 2, 224 - s2)); c1 = max(0, min(int(cc.mean()) - s2 // 2, 224 - s2))
    xs[0, :, r1:r1 + s2, c1:c1 + s2] = torch.where(cm[:, None, None], resize_patch(p, s2), xs[0, :, r1:r1 + s2, c1:c1 + s2])
    msq = np.zeros_like(hm); msq[r1:r1 + s2, c1:c1 + s2] = True
    q = pipe._forward(xs)[0][0, 0].numpy(); qn = (q - q.min()) / (q.max() - q.min())
    print(f"square {s2}px centred on hand: QACC {(qn[msq] > 0.5).mean():.2f}, max outside {q[~msq].max():.2f}, objs outside " +
          " ".join(f"{l - LABEL_OBJECT0}:{q[(L == l) & ~msq].max() if ((L == l) & ~msq).any() else float('nan'):.2f}" for l in np.unique(L) if l >= LABEL_OBJECT0))
