#!/usr/bin/env python3
"""Open-loop replay of a traced demo: the actuator's applied commands through a fresh piezo
plant (checks the trace reproduces y), and with each held command replaced by the one the
controller computed for that tick (the ringing the command path alone caused).

Usage: tools/kick_replay.py TRACE_DIR (see tools/kick_attribution.py)
"""
import sys, numpy as np
sys.path.insert(0, __import__('os').path.dirname(__file__))
import kick_attribution as ka
from phaser_ros.core.transducer import make_transducer
from scipy.signal import butter,sosfiltfilt
d=ka.Path(sys.argv[1])
act,ctl,sp=(ka._load(d,n) for n in ("actuator","controller","setpoint"))
segs=ka.segments(ctl)
kc=ka.grid(ctl["deadline_ns"]); kA=ka.grid(act["deadline_ns"])
ia={int(k):i for i,k in enumerate(kA)}
ctl_by_k={}
for i,k in enumerate(kc): ctl_by_k.setdefault(int(k),i)
hi=butter(4,100.0,"highpass",fs=1000.0,output="sos")
modes=["open_loop","variable","inverse_preisach"]
for n,(i0,i1) in enumerate(segs):
    k0,k1=int(kc[i0])-300,int(kc[i1-1])
    rows=[ia[k] for k in range(k0,k1) if k in ia]
    u=act["u"][rows]; y=act["y"][rows]
    # ideal: the command of the controller cycle k-1 (if it ran), else the applied one
    ui=u.copy(); nrep=0
    ks=kA[rows]
    for j,k in enumerate(ks):
        c=ctl_by_k.get(int(k)-1)
        if c is not None and ctl["u"][c]!=u[j]:
            ui[j]=ctl["u"][c]; nrep+=1
    def sim(us):
        p=make_transducer("piezo",fs_hz=1000.0,noise_std=0.0)
        p.reset(us[0]); return np.array([p.step(v) for v in us])
    ys=sim(u); yi=sim(ui)
    h=lambda v: np.max(np.abs(sosfiltfilt(hi,v)[400:-100]))
    print(f"seg {n} {modes[n%3]:17s} ticks {len(rows)} skipped {k1-k0-len(rows)} | traced y hp {h(y):.4f} replay hp {h(ys):.4f} max|replay-y| {np.max(np.abs(ys-y)[300:]):.2e} | ideal cmds replaced {nrep} -> hp {h(yi):.4f}")
