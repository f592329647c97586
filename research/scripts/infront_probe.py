# Research: can a learned probe tell "in front of the
# goal camera" from a view and the goal view? Input written by
#   cargo run --release --example infront_probe -- /tmp/probe
# (9,600 fit views on non-test, non-val scenes; 1,600 on the val episodes' goals). Needs numpy
# and scikit-learn. Prints the val AUC of several probes.
import sys
import numpy as np
from sklearn.decomposition import PCA
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import roc_auc_score
from sklearn.neural_network import MLPClassifier
from sklearn.preprocessing import StandardScaler

d = sys.argv[1] if len(sys.argv) > 1 else '/tmp/probe'
G, S = 2048, 40 * 30
row = 4 + 2 * G + 2 * S
fit = np.fromfile(f'{d}/fit.f32', dtype='<f4').reshape(-1, row)
val = np.fromfile(f'{d}/val.f32', dtype='<f4').reshape(-1, row)
print(len(fit), 'fit views', fit[:, 0].mean().round(3), 'in front;', len(val), 'val views', val[:, 0].mean().round(3), 'in front')

def parts(a):
    go, gg = a[:, 4:4 + G], a[:, 4 + G:4 + 2 * G]
    so, sg = a[:, 4 + 2 * G:4 + 2 * G + S], a[:, 4 + 2 * G + S:]
    return go, gg, so, sg

def feats(a, kind):
    go, gg, so, sg = parts(a)
    if kind == 'vlad':
        return np.hstack([go * gg, go - gg])
    if kind == 'grey':
        return np.hstack([so, sg, so - sg])
    return np.hstack([go * gg, go - gg, so, sg, so - sg])

yf, yv = fit[:, 0] > 0.5, val[:, 0] > 0.5
for kind in ['vlad', 'grey', 'both']:
    Xf, Xv = feats(fit, kind), feats(val, kind)
    sc = StandardScaler().fit(Xf)
    Xf, Xv = sc.transform(Xf), sc.transform(Xv)
    for C in [1e-3, 1e-2]:
        m = LogisticRegression(C=C, max_iter=2000).fit(Xf, yf)
        print(f'{kind:5s} logistic C={C}: val AUC {roc_auc_score(yv, m.decision_function(Xv)):.3f}, fit AUC {roc_auc_score(yf, m.decision_function(Xf)):.3f}')
    p = PCA(256, random_state=0).fit(Xf)
    Zf, Zv = p.transform(Xf), p.transform(Xv)
    m = MLPClassifier((256, 64), alpha=1e-2, max_iter=300, early_stopping=True, random_state=0).fit(Zf, yf)
    print(f'{kind:5s} MLP on PCA-256: val AUC {roc_auc_score(yv, m.predict_proba(Zv)[:, 1]):.3f}, fit AUC {roc_auc_score(yf, m.predict_proba(Zf)[:, 1]):.3f}')
# What the views' offsets alone say (the label's geometry): along-axis distance by label.
print('val |along| median m', np.median(np.abs(val[:, 1])).round(2), '|lateral| median m', np.median(np.abs(val[:, 2])).round(2))
