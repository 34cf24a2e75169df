# ruff: noqa  (a research probe kept as it ran; see its docstring)
"""Grounding probe: from the frame at the first reach step and the instruction, which of the 3 slots is the target?

    python benchmarks/probes/grounding_probe.py STORE VARIANT EPOCHS

A 3-way classifier (the ConvEncoder stages + text encoder + MLP) trained on 80% of the pick_place episodes of STORE,
scored on the other 20%: it isolates the language-grounding decision that a BC policy makes once per episode.
VARIANT switches: ``film``, ``colorword`` (keep only the colour word), ``attn`` (learned n-gram salience),
``idf`` (IDF-weighted n-gram mean), ``smallinit``. Results: docs/experiments/stage3_cpu_budget.md.
"""
import os, sys, numpy as np, torch, torch.nn as nn, torch.nn.functional as F
torch.set_num_threads(1); torch.set_flush_denormal(True); torch.manual_seed(0)
from himem.data.store import EpisodeStore
from himem.models.text import TextEncoder
from himem.models.vision import _Stage
s = EpisodeStore(sys.argv[1]); variant = sys.argv[2]; epochs = int(sys.argv[3])
X, P, INS, Y = [], [], [], []
for i in s.episode_indices():
    e = s.read_episode(i)
    ph = np.asarray(e.metadata["phase"]); t = int(np.argmax(ph == 2))  # first reach step
    X.append(np.stack([e.images["front"][t], e.images["wrist"][t]]))
    CW = ["red","green","blue","yellow","purple","orange","cyan"]
    INS.append(" ".join(w for w in e.instruction.split() if w in CW) if "colorword" in variant else e.instruction)
    Y.append(int(np.sign(e.action[t, 0]) + 1) if abs(e.action[t, 0]) > 0.008 else 1)
X = torch.from_numpy(np.stack(X)).permute(0, 1, 4, 2, 3).float() / 255; Y = torch.tensor(Y)
print("N", len(Y), "class balance", torch.bincount(Y).tolist())
n_tr = int(0.8 * len(Y)); D = 64
import zlib
from himem.models.text import ngrams
class AttnText(nn.Module):
    def __init__(self, d, buckets=4096, q=1):
        super().__init__(); self.emb = nn.Embedding(buckets, d); nn.init.normal_(self.emb.weight, std=float(os.environ.get("STD", 0.5)))
        self.score = nn.Embedding(buckets, 1); nn.init.zeros_(self.score.weight); self.b = buckets
    def forward(self, texts):
        ids = [[zlib.crc32(g.encode()) % self.b for g in ngrams(t)] or [0] for t in texts]
        L = max(map(len, ids)); m = torch.tensor([[1] * len(i) + [0] * (L - len(i)) for i in ids]).bool()
        t = torch.tensor([i + [0] * (L - len(i)) for i in ids])
        w = self.score(t)[..., 0].masked_fill(~m, -1e9).softmax(-1)  # learned per-n-gram salience
        return (w[..., None] * self.emb(t)).sum(1)
class M(nn.Module):
    def __init__(s_):
        super().__init__(); ch = [3, 32, 64, 64, 64]
        s_.st = nn.ModuleList([_Stage(a, b) for a, b in zip(ch[:-1], ch[1:])]); s_.text = AttnText(D) if 'attn' in variant else TextEncoder(D)
        s_.film = nn.ModuleList([nn.Linear(D, 2 * c) for c in ch[1:]])
        s_.head = nn.Sequential(nn.Linear(2 * 64 * 4 + D, 128), nn.SiLU(), nn.Linear(128, 3))
    def forward(s_, x, ins):
        B = x.shape[0]; t = s_.text(ins); h = x.flatten(0, 1); tt = t.repeat_interleave(2, 0)
        for st, f in zip(s_.st, s_.film):
            h = st(h)
            if "film" in variant: g, b = f(tt).chunk(2, -1); h = h * (1 + g[..., None, None]) + b[..., None, None]
        return s_.head(torch.cat([h.reshape(B, -1), t], -1))
m = M()
if 'idf' in variant:
    import zlib, math
    from himem.models.text import ngrams
    df = {}
    for t in set(INS[:n_tr]) if False else INS[:n_tr]:
        for g in set(ngrams(t)): df[g] = df.get(g, 0) + 1
    N = n_tr
    class IdfText(nn.Module):
        def __init__(self, d):
            super().__init__(); self.emb = nn.Embedding(4096, d); nn.init.normal_(self.emb.weight, std=0.5)
        def forward(self, texts):
            out = []
            for t in texts:
                gs = ngrams(t); w = torch.tensor([math.log((N + 1) / (df.get(g, 0) + 1)) for g in gs])
                e = self.emb(torch.tensor([zlib.crc32(g.encode()) % 4096 for g in gs]))
                out.append((w[:, None] * e).sum(0) / w.sum().clamp(min=1e-6))
            return torch.stack(out)
    m.text = IdfText(D)
if 'smallinit' in variant: nn.init.normal_(m.text.bag.weight, std=0.02)
if 'unit' in variant: nn.init.normal_(m.text.bag.weight, std=1.0)
opt = torch.optim.AdamW(m.parameters(), 1e-3, weight_decay=0.01)
for ep in range(epochs):
    perm = torch.randperm(n_tr)
    for j in range(0, n_tr, 64):
        idx = perm[j:j + 64]
        loss = F.cross_entropy(m(X[idx], [INS[i] for i in idx]), Y[idx]); opt.zero_grad(); loss.backward(); opt.step()
    if ep % 10 == 9 or ep == epochs - 1:
        with torch.no_grad():
            tr = (m(X[:n_tr], INS[:n_tr]).argmax(-1) == Y[:n_tr]).float().mean().item()
            te = (m(X[n_tr:], INS[n_tr:]).argmax(-1) == Y[n_tr:]).float().mean().item()
        print(f"epoch {ep+1} loss {loss.item():.3f} train acc {tr:.2f} held-out acc {te:.2f}", flush=True)
