# Research; input as in infront_from_circle.py.
# Advance segments (runs of F) in teacher traces: does the template score's change along
# the advance tell approaching from receding?
import glob, re, sys, json
seg_rows = []
eps = {}
for f in glob.glob('runs/s15/traces/*.txt'):
    lines = open(f).read().splitlines()
    if not lines or not lines[-1].startswith('steps'):
        continue
    eid = int(f.split('/')[-1][:-4])
    succ = 'success true' in lines[-1]
    rows = []
    for l in lines[1:-1]:
        m = re.match(r'\s*(\d+) x\s+(\S+) y\s+(\S+) yaw\s+(\S+) \| geo (\S+) yaw_err\s+(\S+) \| n\s+(\d+) \| tmpl\s+(\S+) s (\S+) off\s+(\S+) ahead (\S+) .*\| (\w)', l)
        if m:
            rows.append(dict(step=int(m[1]), geo=float(m[5]), yerr=float(m[6]), n=int(m[7]), t=float(m[8]), s=float(m[9]), ahead=float(m[11]), a=m[12]))
    eps[eid] = (succ, rows)
    i = 0
    while i < len(rows):
        if rows[i]['a'] != 'F':
            i += 1; continue
        j = i
        while j + 1 < len(rows) and rows[j + 1]['a'] == 'F':
            j += 1
        if j + 1 < len(rows) and j - i + 1 >= 3:
            seg = rows[i:j + 1]
            seg_rows.append(dict(ep=eid, k=j - i + 1, dt=seg[-1]['t'] - seg[0]['t'],
                                 dt1=seg[1]['t'] - seg[0]['t'],
                                 dgeo=rows[j + 1]['geo'] - seg[0]['geo'],
                                 t0=seg[0]['t'], tmax=max(r['t'] for r in seg), s0=seg[0]['s'], s1=seg[-1]['s']))
        i = j + 1
print(len(eps), 'episodes', sum(e[0] for e in eps.values()), 'successes;', len(seg_rows), 'advances of >= 3 forwards')
appr = [r for r in seg_rows if r['dgeo'] < -0.2]
rec = [r for r in seg_rows if r['dgeo'] > 0.2]
print('approaching', len(appr), 'receding', len(rec))
def auc(pos, neg):
    w = 0
    for p in pos:
        for q in neg:
            w += 1 if p > q else 0.5 if p == q else 0
    return w / max(1, len(pos) * len(neg))
for key in ['dt', 'dt1']:
    print(key, 'AUC (score rises when approaching):', round(auc([r[key] for r in appr], [r[key] for r in rec]), 3))
    for thr in [-0.1, -0.05, 0.0]:
        tp = sum(r[key] < thr for r in rec); fp = sum(r[key] < thr for r in appr)
        print(f'  {key} < {thr}: flags {tp}/{len(rec)} receding, {fp}/{len(appr)} approaching')
