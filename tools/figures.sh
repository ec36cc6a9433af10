#!/usr/bin/env bash
# The method's figures, regenerated: Sod KD vs DF with C4O4; Sod DF with C4O4 vs C4O2
# (DF C4O2 needs the regularisation df_norm=moment eps_df=0.01 to reach t = 0.2; the
# plain run fails near t = 0.11); sphere profiles with C6O4 against the exact solution
# (DF C6O4 needs s_floor at the vacuum edge). Output: docs/figs/*.png.
#   bash tools/figures.sh [PYTHON]
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${1:-python}
T=$(mktemp -d)
R="$PY -m psph.run"
$R sod --set scheme=KD --set kernel=C4O4 --set h_mode=fixed --set progress=false -o $T/kd44
$R sod --set scheme=DF --set kernel=C4O4 --set h_mode=fixed --set progress=false -o $T/df44
$R sod --set scheme=DF --set kernel=C4O2 --set df_norm=moment --set eps_df=0.01 --set h_mode=fixed --set progress=false -o $T/df42
$PY tools/plot_1d.py $T/kd44/snap_0001.h5 $T/df44/snap_0001.h5 -o docs/figs/sod_kd_vs_df_c4o4.png
$PY tools/plot_1d.py $T/df44/snap_0001.h5 $T/df42/snap_0001.h5 --label "DF C4O4" \
    --label "DF C4O2 (df_norm=moment, eps_df=0.01)" -o docs/figs/sod_df_c4o4_vs_c4o2.png
$PY tools/plot_1d.py $T/kd44/snap_0001.h5 $T/df44/snap_0001.h5 --xlim 0.55 0.95 -o docs/figs/sod_contact_zoom.png
$R sphere --set scheme=DF --set kernel=C6O4 --set s_floor=0.1 --set n_particles=30000 --set h_mode=fixed --set progress=false -o $T/sph
$PY tools/plot_radial.py $T/sph/snap_0001.h5 -o docs/figs/sphere_df_c6o4.png
echo "figures in docs/figs; runs in $T"
