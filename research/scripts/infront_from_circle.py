# Research. Input: the teacher's traces of all 160 val
# episodes, written by:
#   for i in $(seq 0 159); do target/release/examples/episode_trace --episodes \
#     models/eval/val_episodes.json --config C --id $i > runs/s15/traces/$i.txt; done
# (C: [control] action_seed = 1, the default scan rules). Run from the repo root.
# Can a full scan circle tell "in front of the goal camera" from "behind"? Circles from the
# teacher's val traces (runs/s15/traces), label from the simulator pose at the circle's end.
import glob, re, json, numpy as np
eps = {e['id']: e for e in json.load(open('models/eval/val_episodes.json'))['episodes']}
X, Y, G, D = [], [], [], []
pat = re.compile(r'\s*(\d+) x\s+(\S+) y\s+(\S+) yaw\s+(\S+) \| geo (\S+) yaw_err\s+(\S+) \| n\s+(\d+) \| tmpl\s+(\S+) s (\S+) off\s+(\S+) ahead (\S+) \| turns\s+(\d+) best\s+(\S+) to_best\s+(\S+) fwd (\d+) \| (\w)')
for f in glob.glob('runs/s15/traces/*.txt'):
    eid = int(f.split('/')[-1][:-4]); ep = eps[eid]; g = ep['goal']
    rows = [pat.match(l) for l in open(f).read().splitlines()[1:-1]]
    rows = [r for r in rows if r]
    circle = []
    for r in rows:
        turns = int(r[12])
        if turns == 0 and circle:
            circle = []
        circle.append(r)
        if len(circle) == 31:  # a full circle (ScanMemory::CIRCLE_TURNS)
            c = circle[:31]
            t = np.array([float(q[8]) for q in c]); s = np.array([float(q[9]) for q in c])
            o = np.array([float(q[10]) for q in c]); a = np.array([float(q[11]) for q in c])
            n = np.array([float(q[7]) for q in c])
            b = int(np.argmax(t)); opp = (b + 15) % 31
            x, y = float(c[-1][2]), float(c[-1][3])
            ahead_of_goal = (x - g['x']) * np.cos(g['yaw']) + (y - g['y']) * np.sin(g['yaw'])
            feats = [t[b], s[b], abs(o[b]), a[b], t[opp], a[opp], t.mean(), t.std(),
                     np.sort(t)[-2], n.max(), a.mean(), (t > t[b] - 0.05).sum(),
                     t[(b + 1) % 31] + t[b - 1], a[(b + 1) % 31] + a[b - 1]]
            X.append(feats); Y.append(ahead_of_goal > 0); G.append(ep['scene_seed']); D.append(float(c[-1][5]))
            circle = []
X, Y, G, D = np.array(X), np.array(Y), np.array(G), np.array(D)
print(len(X), 'circles', Y.mean().round(3), 'in front')
def auc(p, y):
    pos, neg = p[y], p[~y]
    return ((pos[:, None] > neg[None, :]).mean() + 0.5 * (pos[:, None] == neg[None, :]).mean())
names = ['best score', 'best scale', '|best offset|', 'ahead at best', 'score opposite', 'ahead opposite', 'mean score', 'score std', '2nd score', 'max n_match', 'mean ahead', 'near-best count', 'neighbour scores', 'neighbour ahead']
for i, nm in enumerate(names):
    a = auc(X[:, i], Y); print(f'  {nm}: AUC {max(a, 1 - a):.3f}' + (' (lower = in front)' if a < 0.5 else ''))
# logistic regression, leave-one-scene-out
def fit(Xt, yt, l2=1e-2, it=2000):
    mu, sd = Xt.mean(0), Xt.std(0) + 1e-6
    Z = (Xt - mu) / sd; w = np.zeros(Z.shape[1]); b = 0.0
    for _ in range(it):
        p = 1 / (1 + np.exp(-(Z @ w + b)))
        gw = Z.T @ (p - yt) / len(yt) + l2 * w; gb = (p - yt).mean()
        w -= 0.5 * gw; b -= 0.5 * gb
    return lambda Xq: 1 / (1 + np.exp(-(((Xq - mu) / sd) @ w + b)))
P = np.zeros(len(X))
for sc in np.unique(G):
    m = G == sc
    P[m] = fit(X[~m], Y[~m].astype(float))(X[m])
print('logistic, leave-one-scene-out: AUC', round(auc(P, Y), 3), 'accuracy', round(((P > 0.5) == Y).mean(), 3), 'majority', round(max(Y.mean(), 1 - Y.mean()), 3))
near = D < 2.5
print('  circles within 2.5 m (geodesic) of the goal:', near.sum(), 'AUC', round(auc(P[near], Y[near]), 3))
