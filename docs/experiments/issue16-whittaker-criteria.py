"""Issue 16 prototype (session 8): the Whittaker smoother of order 1 and 2 on the recorded
depth-beam ranges (dvl_sonar0) of ../shared/data/thesis-runs, N(0, s^2) added, lambda chosen by
REML (the differenced likelihood), GCV, leave-one-out and against the truth; prints the RMSE
against the noise-free range per run and s. Needs numpy and rosbags (pip). Run it in an empty
folder: it extracts the ranges to <bag>.npy first. Seeds fixed."""
import glob, numpy as np, os, sys
from pathlib import Path
BAGS = os.environ.get('BAGS', '../shared/data/thesis-runs')
if not glob.glob('*.npy'):
    from rosbags.highlevel import AnyReader
    for f in sorted(glob.glob(BAGS + '/*.bag')):
        with AnyReader([Path(f)]) as r:
            conns = [c for c in r.connections if c.topic == '/desistek_saga/dvl_sonar0']
            t, v = [], []
            for c, ts, raw in r.messages(connections=conns):
                t.append(ts * 1e-9); v.append(r.deserialize(raw, c.msgtype).range)
        np.save(os.path.basename(f) + '.npy', np.array([t, v]))
files=sorted(glob.glob('*.npy'))
def dmat(n,d):
    D=np.eye(n)
    for _ in range(d): D=np.diff(D,axis=0)
    return D
lams=10.0**np.arange(-3,7.01,0.5)
cache={}
def mats(n,d):
    if (n,d) not in cache:
        D=dmat(n,d); cache[(n,d)]=(D,D.T@D,D@D.T)
    return cache[(n,d)]
def evaluate(y,truth,d):
    n=len(y); D,DtD,DDt=mats(n,d)
    out={}
    res=[]
    z=D@y
    for lam in lams:  # lam = r/q
        A=np.eye(n)+lam*DtD
        H=np.linalg.inv(A)
        yh=H@y
        e=y-yh
        hkk=np.diag(H)
        gcv=n*np.sum(e**2)/(n-np.trace(H))**2
        loo=np.sum((e/(1-hkk))**2)
        rho=1/lam
        S=rho*np.eye(n-d)+DDt
        L=np.linalg.cholesky(S)
        w=np.linalg.solve(L,z)
        rhat=w@w/(n-d)
        ml=(n-d)*np.log(max(rhat,1e-300))+2*np.sum(np.log(np.diag(L)))
        mse=np.sqrt(np.mean((yh-truth)**2))
        res.append((lam,ml,gcv,loo,mse))
    res=np.array(res)
    pick=lambda c: res[np.argmin(res[:,c]),4]
    return dict(ml=pick(1),gcv=pick(2),loo=pick(3),oracle=res[:,4].min())
rng=np.random.default_rng(1)
sig=[0,0.01,0.1,0.5,1.0]
for f in files:
    t,v=np.load(f)
    v=v[np.isfinite(v)]
    row=[]
    for s in sig:
        acc={}
        for seed in range(2):
            y=v+s*rng.standard_normal(len(v))
            for d in (1,2):
                r=evaluate(y,v,d)
                for k,x in r.items(): acc.setdefault((d,k),[]).append(x)
        raw=s
        row.append((s,{k:np.mean(x) for k,x in acc.items()}))
    print(f[:-8])
    for s,a in row:
        print(f"  s={s:5}: raw {s:.4f} | " + " ".join(f"o{d}{k}={a[(d,k)]:.4f}" for d in (1,2) for k in ('ml','gcv','loo','oracle')))
    sys.stdout.flush()
