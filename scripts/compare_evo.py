"""Why evo_ape and `tensorpipe evaluate` report different position errors on Vicon data.

Usage: python scripts/compare_evo.py OUT/evaluation/tum
Prints, per hand, the RMSE (mm) after a per-hand rigid fit (evo-like nearest-stamp association and
linear interpolation), after one rigid fit for both hands (what evaluate does), and after one fit
for both hands plus a constant marker lever per hand in the truth's hand frame.
"""
import numpy as np, sys
from scipy.spatial.transform import Rotation
d = sys.argv[1]
def load(p):
    a = np.loadtxt(p, comments="#"); return a[:,0], a[:,1:4], a[:,4:8]
def kabsch(src, dst):
    ms, md = src.mean(0), dst.mean(0)
    H = (src-ms).T @ (dst-md); U,S,Vt = np.linalg.svd(H)
    D = np.diag([1,1,np.sign(np.linalg.det(Vt.T@U.T))]); R = Vt.T@D@U.T
    return R, md - R@ms
def rmse(a,b): return 1000*np.sqrt(np.mean(np.sum((a-b)**2,1)))
data = {}
for h in ["left","right"]:
    to, po, qo = load(f"{d}/ours_{h}.tum"); tt, pt, qt = load(f"{d}/truth_{h}.tum")
    # evo-like association: nearest truth stamp within 10 ms
    idx = np.searchsorted(tt, to).clip(1, len(tt)-1); idx = np.where(np.abs(tt[idx-1]-to) < np.abs(tt[idx]-to), idx-1, idx)
    ok = np.abs(tt[idx]-to) < 0.01
    R,t = kabsch(po[ok], pt[idx[ok]]); e_assoc = rmse(po[ok]@R.T+t, pt[idx[ok]])
    # interpolate truth onto our times
    pi = np.stack([np.interp(to, tt, pt[:,k], left=np.nan, right=np.nan) for k in range(3)],1)
    ok2 = np.isfinite(pi).all(1)
    R2,t2 = kabsch(po[ok2], pi[ok2]); e_interp = rmse(po[ok2]@R2.T+t2, pi[ok2])
    Rt = Rotation.from_quat(qt[idx]).as_matrix()
    data[h] = (po[ok], pt[idx[ok]], Rt[ok])
    print(h, f"evo-like per hand {e_assoc:.1f} mm ({ok.sum()} pairs); interpolated per hand {e_interp:.1f} mm ({ok2.sum()})")
# pooled
src = np.concatenate([data[h][0] for h in data]); dst = np.concatenate([data[h][1] for h in data])
R,t = kabsch(src, dst)
for h in data: print(h, f"pooled both hands {rmse(data[h][0]@R.T+t, data[h][1]):.1f} mm")
# pooled + lever per hand: marker = T(p) + R_truth l_h ; alternate
levers = {h: np.zeros(3) for h in data}
for it in range(30):
    dst_c = np.concatenate([data[h][1] - np.einsum("nij,j->ni", data[h][2], levers[h]) for h in data])
    R,t = kabsch(src, dst_c)
    for h in data:
        p, m, Rt = data[h]; r = m - (p@R.T+t)   # = Rt l
        levers[h] = np.linalg.lstsq(Rt.reshape(-1,3), r.reshape(-1), rcond=None)[0]
for h in data:
    p, m, Rt = data[h]
    print(h, f"pooled + lever {1000*levers[h].round(4)} mm: {rmse(p@R.T+t + np.einsum('nij,j->ni', Rt, levers[h]), m):.1f} mm;"
          f" per hand + lever:", end=" ")
    l = np.zeros(3)
    for it in range(30):
        R1,t1 = kabsch(p, m - np.einsum("nij,j->ni", Rt, l)); r = m-(p@R1.T+t1); l = np.linalg.lstsq(Rt.reshape(-1,3), r.reshape(-1), rcond=None)[0]
    print(f"{rmse(p@R1.T+t1+np.einsum('nij,j->ni', Rt, l), m):.1f} mm")
