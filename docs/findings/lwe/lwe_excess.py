"""Paired excess of the LWE over the no-LWE reference, per seed, against the floor: (rho - rho_ref) / floor.
Usage: PYTHONPATH=. python3 docs/findings/lwe/lwe_excess.py SCAN_STORE REF_STORE (the grid=lwe_scan store and
the same grid with lwe.amplitude_m=0.0 lwe.cooling_width_m=inf)."""
import sys
import numpy as np
from ristretto_grid.grid.store import open_store
from ristretto_grid.analysis import lwe_scan as S
from ristretto_grid.analysis.tables import outer_mean, statuses
def runs(path):
    ds=open_store(path); v=S._values(ds); st=statuses(ds)
    rho=np.asarray(outer_mean(ds,'rho_star').values,float)
    fl=np.asarray(outer_mean(ds,'rho_star_lwe_fit').values,float) if 'rho_star_lwe_fit' in ds else np.full(len(rho),np.nan)
    seed=np.asarray(ds.seed.values).astype(int)
    out={}
    for i in range(len(rho)):
        cond = v['condition'][i] if v['atmosphere'][i] else 'no atmosphere'
        panel=f"{cond}, petal modes {v['petal'][i]}, {v['gain_mode'][i]} gains"
        out[(panel, v['width'][i], v['amplitude'][i], seed[i])]=(st[i], rho[i], fl[i])
    return out
scan=runs(sys.argv[1]); ref=runs(sys.argv[2])
refp={(k[0],k[3]):v[1] for k,v in ref.items()}
panels=sorted({k[0] for k in scan}); widths=sorted({k[1] for k in scan})
for amp in (1e-7, 3e-7):
    print(f"\n{amp*1e6:g} um: (rho - rho_ref) / floor, per seed paired, mean ± SE")
    print("| panel | " + " | ".join(S.width_label(w) for w in widths) + " |")
    print("|---|" + "---|"*len(widths))
    for p in panels:
        row=[]
        for w in widths:
            r=[(scan[(p,w,amp,s)][1]-refp[(p,s)])/scan[(p,w,amp,s)][2] for s in (1,2,3) if scan[(p,w,amp,s)][0]=='ok']
            r=np.array(r)
            row.append(f"{r.mean():.2f} ± {r.std(ddof=1)/np.sqrt(len(r)):.2f}" if len(r)>1 else "—")
        print(f"| {p} | " + " | ".join(row) + " |")
