#!/bin/bash
# Critic probe over the numbered checkpoints of every quick run of docs/RESULTS.md (run
# folders under runs/, a release build in target/release); prints the table.
cd "$(dirname "$0")/../.."
mkdir -p runs/probe
for run in quick-gqrm quick-dpmd quick-sft quick-gqrm-noreverse quick-gqrm-none quick-gqrm-unperturbed quick-gqrm-fixed-lambda quick-gqrm-reverse diag-sft-none quick-gqrm-softprompt; do
  for r in 000050 000075 000100 000150; do
    f=runs/$run/checkpoints/round-$r.safetensors
    [ -f $f ] || continue
    out=runs/probe/$run-$r.json
    [ -f $out ] && continue
    target/release/xnavdp probe-critic --checkpoint $f --split train --scenes 2 --envs 1 --decisions 8 --json $out > /dev/null 2>runs/probe/$run-$r.err || echo "failed $run $r"
  done
done
python3 - <<'PY'
import json,glob,os
rows=[]
for f in sorted(glob.glob('runs/probe/*.json')):
    r=json.load(open(f))['report']
    name=os.path.basename(f)[:-5]
    rows.append((name,r))
print("| checkpoint | states | ρ(Δ,Q) | ρ(Δ,filter) | oracle>cand by Q | by filter | by Δ | Δ cand | Δ oracle | blocked | length cand (m) | Q spread |")
for n,r in rows:
    print(f"| {n} | {r['states']} | {r['rho_q']:.3f} | {r['rho_filter']:.3f} | {r['oracle_above_q']:.2f} | {r['oracle_above_filter']:.2f} | {r['oracle_above_progress']:.2f} | {r['progress_candidates']:.2f} | {r['progress_oracle']:.2f} | {r['blocked']:.3f} | {r['length_candidates']:.2f} | {r['q_spread']:.4f} |")
PY
