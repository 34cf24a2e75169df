# ruff: noqa  (a research probe kept as it ran; see its docstring)
"""Behaviour-cloning probe: what limits a small closed-loop policy on one suite task? (research tool, not a test)

    python benchmarks/probes/bc_probe.py VARIANT STEPS [TASK] [STORE]

Trains a single-frame BC policy (encoder + MLP, batch 64, AdamW 1e-3) on the TASK episodes of STORE (32 px
recommended; make one with ``himem collect``) and rolls it out on 30 unseen eval seeds (from 1_000_000, or SEED0).
Prints one JSON line: success and failure reasons (wrong block / truncated / ...).

VARIANT is a "_"-joined list of switches: ``flat`` (the ConvEncoder design: flattened 2x2 map) or ``film``
(FiLM from the instruction at every conv stage), ``ssm`` (spatial-softmax keypoints), ``xattn`` (a transformer
over 4x4 patch tokens of both views), ``aug`` (+-2 px shifts), ``colorword`` (oracle: keep only the colour word of
the instruction), ``minilm`` / ``attntext`` (other text encoders), ``chunk`` (predict CK actions, weights
1, WREST, WREST, ...). Environment: CK, WREST, BW (extra sampling weight of segment-start steps), SEED0, DBG
(print where truncated episodes closed the gripper), VERB (per-step trace of the first 3 episodes).
Results of the 2026-12-12 runs: docs/experiments/stage3_cpu_budget.md.
"""
import os, sys, time, json, numpy as np, torch, torch.nn as nn, torch.nn.functional as F
torch.set_flush_denormal(True); torch.set_num_threads(2); torch.manual_seed(0)
from himem.data.store import EpisodeStore
from himem.models.text import TextEncoder
from himem.models.vision import _Stage
variant, steps = sys.argv[1], int(sys.argv[2]); task = sys.argv[3] if len(sys.argv) > 3 else "pick_place"
store_root = sys.argv[4] if len(sys.argv) > 4 else "runs/quickstart/data"
s = EpisodeStore(store_root)
eps = [s.read_episode(i) for i in s.episode_indices() if s.info(i).task == task] if hasattr(s.info(0), 'task') else None
if eps is None:
    eps = [e for e in (s.read_episode(i) for i in s.episode_indices()) if e.task == task]
print(len(eps), "episodes")
IMG = torch.cat([torch.from_numpy(np.stack([e.images["front"], e.images["wrist"]], 1)) for e in eps])  # N,2,H,W,3
IMG = IMG.permute(0, 1, 4, 2, 3).contiguous()  # N,2,3,H,W uint8
PRO = torch.cat([torch.from_numpy(e.proprio) for e in eps]).float()
ACT = torch.cat([torch.from_numpy(e.action) for e in eps]).float()
CW = ["red","green","blue","yellow","purple","orange","cyan"]
def cw(s):
    return " ".join(w for w in s.split() if w in CW) if "colorword" in variant else s
INS = sum([[cw(e.instruction)] * e.length for e in eps], [])
ASC = torch.tensor([20., 20., 20., 1.])
K = int(os.environ.get("CK", 8)) if "chunk" in variant else 1
# chunk targets: action t..t+K-1 within the episode (masked past the end)
offs = np.cumsum([0] + [e.length for e in eps]); CH, CM = [], []
for e, o in zip(eps, offs):
    for t in range(e.length):
        idx = [min(t + k, e.length - 1) for k in range(K)]
        CH.append(torch.from_numpy(e.action[idx])); CM.append(torch.tensor([t + k < e.length - 1 for k in range(K)]))
CH = torch.stack(CH).float(); CM = torch.stack(CM).float()
BW = float(os.environ.get("BW", 0))  # extra sampling weight of segment-start steps
SEG = torch.cat([torch.from_numpy(np.r_[1, np.diff(np.asarray(e.metadata["segment"])) != 0]) for e in eps]).float()
SW = 1 + BW * SEG
S_ = IMG.shape[-1]; D = 128

import zlib
from himem.models.text import ngrams
class AttnText(nn.Module):
    """hashed n-gram embeddings -> Q learned queries attend -> concat -> linear."""
    def __init__(self, d, buckets=4096, q=4):
        super().__init__(); self.emb = nn.Embedding(buckets, d); nn.init.normal_(self.emb.weight, std=0.5)
        self.q = nn.Parameter(torch.randn(q, d) * 0.1); self.k = nn.Linear(d, d); self.out = nn.Sequential(nn.Linear(q * d, d), nn.LayerNorm(d)); self.b = buckets
    def forward(self, texts):
        ids = [[zlib.crc32(g.encode()) % self.b for g in ngrams(t)] or [0] for t in texts]
        L = max(map(len, ids)); m = torch.tensor([[1] * len(i) + [0] * (L - len(i)) for i in ids]).bool()
        x = self.emb(torch.tensor([i + [0] * (L - len(i)) for i in ids]))  # B,L,d
        att = torch.einsum("qd,bld->bql", self.q, self.k(x)) / x.shape[-1] ** 0.5
        att = att.masked_fill(~m[:, None], -1e9).softmax(-1)
        return self.out(torch.einsum("bql,bld->bqd", att, x).flatten(1))
class Film(nn.Module):
    def __init__(self, d, c): super().__init__(); self.l = nn.Linear(d, 2 * c); nn.init.zeros_(self.l.weight); nn.init.zeros_(self.l.bias)
    def forward(self, x, t): g, b = self.l(t).chunk(2, -1); return x * (1 + g[..., None, None]) + b[..., None, None]

class Enc(nn.Module):
    def __init__(self, v):
        super().__init__(); self.v = v
        widths = [32, 64, 64, 64] if v.startswith("flat") else [32, 64, 64]
        ch = [3] + widths
        self.stages = nn.ModuleList([_Stage(a, b) for a, b in zip(ch[:-1], ch[1:])])
        self.text = AttnText(D) if 'attntext' in v else TextEncoder(D, kind='minilm' if 'minilm' in v else 'hash')
        self.film = nn.ModuleList([Film(D, c) for c in widths]) if "film" in v else None
        m = S_ // 2 ** len(widths)
        self.m = m
        if v.split("_")[0] in ("flat", "film") and "ssm" not in v:
            self.proj = nn.Sequential(nn.Flatten(), nn.Linear(widths[-1] * m * m, D), nn.LayerNorm(D))
            outd = D
        if "ssm" in v:
            self.kp = nn.Conv2d(widths[-1], 32, 1)
            self.proj = nn.Sequential(nn.Linear(64 + widths[-1] * m * m, D), nn.LayerNorm(D))
        if "xattn" in v:
            self.patch = nn.Linear(widths[-1], D); self.pos = nn.Parameter(torch.randn(2, m * m, D) * 0.02)
            self.tf = nn.TransformerEncoder(nn.TransformerEncoderLayer(D, 4, 2 * D, 0.0, batch_first=True, norm_first=True), 2)
        self.prop = nn.Sequential(nn.Linear(5, D), nn.SiLU(), nn.Linear(D, D))
        self.fuse = nn.Sequential(nn.Linear(4 * D, D), nn.SiLU(), nn.Linear(D, D), nn.LayerNorm(D))
    def forward(self, img, pro, ins):
        B = img.shape[0]; t = self.text(ins); p = self.prop(pro)
        x = img.flatten(0, 1).float() / 255
        tt = t.repeat_interleave(2, 0)
        for i, st in enumerate(self.stages):
            x = st(x)
            if self.film is not None: x = self.film[i](x, tt)
        if "xattn" in self.v:
            tok = self.patch(x.flatten(2).transpose(1, 2)).reshape(B, 2, -1, D) + self.pos  # B,2,mm,D
            seq = torch.cat([t[:, None], p[:, None], tok.flatten(1, 2)], 1)
            h = self.tf(seq)
            return self.fuse(torch.cat([h[:, 0], h[:, 1], t, p], -1))
        if "ssm" in self.v:
            k = self.kp(x).flatten(2).softmax(-1).reshape(-1, 32, self.m, self.m)
            g = torch.linspace(-1, 1, self.m)
            kx = (k.sum(2) * g).sum(-1); ky = (k.sum(3) * g).sum(-1)
            f = self.proj(torch.cat([kx, ky, x.flatten(1)], -1)).reshape(B, 2, D)
        else:
            f = self.proj(x).reshape(B, 2, D)
        return self.fuse(torch.cat([f[:, 0], f[:, 1], t, p], -1))

enc = Enc(variant)
if 'maxbag' in variant: enc.text.bag.mode = 'max'
if 'sumbag' in variant: enc.text.bag.mode = 'sum'
if 'smallinit' in variant: nn.init.normal_(enc.text.bag.weight, std=0.02)
head = nn.Sequential(nn.Linear(D, 256), nn.SiLU(), nn.Linear(256, 256), nn.SiLU(), nn.Linear(256, 4 * K))
params = list(enc.parameters()) + list(head.parameters())
print("params", sum(p.numel() for p in params))
opt = torch.optim.AdamW(params, 1e-3, weight_decay=0.01)
sched = torch.optim.lr_scheduler.OneCycleLR(opt, 1e-3, total_steps=steps, pct_start=0.05)
N = len(PRO); g = torch.Generator().manual_seed(0)
t0 = time.time()
for it in range(steps):
    idx = torch.multinomial(SW, 64, replacement=True, generator=g)
    img = IMG[idx]
    if "aug" in variant:  # random shift +-2 px
        pad = F.pad(img.flatten(0, 1).float(), (2, 2, 2, 2), mode="replicate")
        dx, dy = np.random.randint(0, 5, 2); img = pad[..., dy:dy + S_, dx:dx + S_].reshape(img.shape)
    out = head(enc(img, PRO[idx], [INS[i] for i in idx]))
    err = (out.reshape(-1, K, 4) - CH[idx] * ASC).pow(2).mean(-1)
    wk = torch.ones(K); wk[1:] = float(os.environ.get("WREST", 1.0))
    loss = (err * CM[idx] * wk).sum() / (CM[idx] * wk).sum().clamp(min=1)
    opt.zero_grad(); loss.backward(); opt.step(); sched.step()
    if it % 200 == 0: print(it, f"{loss.item():.4f}", f"{time.time()-t0:.0f}s", flush=True)
print("train s", time.time() - t0)
# closed loop
from himem.envs import make_env
env = make_env(task, image_size=S_)
enc.eval(); head.eval(); succ = 0; reasons = {}
n_eval = 30
import os; s0 = int(os.environ.get("SEED0", 1_000_000))
for seed in range(s0, s0 + n_eval):
    obs, info = env.reset(seed=seed); done = False; closes = []
    while not done:
        im = torch.from_numpy(np.stack([obs["images"]["front"], obs["images"]["wrist"]])).permute(0, 3, 1, 2)[None]
        with torch.no_grad():
            a = head(enc(im, torch.from_numpy(obs["proprio"]).float()[None], [cw(obs["instruction"])]))[0, :4] / ASC
        ww = env.unwrapped.world
        if a[3] > 0 and (not closes or closes[-1][0] != ww.t - 1):
            tp = ww.objs[f"block{ww.s.target}"].pos
            closes.append((ww.t, (ww.arms[0].pos - tp).round(3).tolist()))
        if os.environ.get("VERB") and seed < s0 + 3:
            print("   t", ww.t, "pos", ww.arms[0].pos.round(3), "tgt", ww.objs[f"block{ww.s.target}"].pos.round(3), "a", a.numpy().round(3), "hold", ww.arms[0].holding)
        obs, r, term, trunc, info = env.step(a.numpy())
        done = term or trunc
    w = env.unwrapped.world; succ += w.success
    if not w.success and not w.failure_reason and os.environ.get("DBG"):
        print("TRUNC seed", seed, "closes", closes[:3])
    k = "ok" if w.success else (w.failure_reason[:25] or "trunc"); reasons[k] = reasons.get(k, 0) + 1
print(json.dumps({"variant": variant, "steps": steps, "task": task, "success": succ / n_eval, "reasons": reasons}))
