"""Compare the poses of two benchmark output folders: every run CSV of each benchmark, row by row
(scene, image, object, score, R, t; the time column is ignored). Prints identical/different counts."""
import sys
from pathlib import Path

a, b = Path(sys.argv[1]), Path(sys.argv[2])
tot_same = tot_diff = 0
for ca in sorted(a.glob("runs/*/*.csv")):
    cb = b / ca.relative_to(a)
    if not cb.is_file():
        print(f"{ca.relative_to(a)}: missing in {b}")
        continue
    ra = {tuple(l.split(",")[:3]): l.rsplit(",", 1)[0] for l in ca.read_text().splitlines()[1:]}
    rb = {tuple(l.split(",")[:3]): l.rsplit(",", 1)[0] for l in cb.read_text().splitlines()[1:]}
    common = sorted(set(ra) & set(rb))
    diff = [k for k in common if ra[k] != rb[k]]
    tot_same += len(common) - len(diff)
    tot_diff += len(diff)
    print(f"{str(ca.relative_to(a)):70s} rows {len(ra)}/{len(rb)} common {len(common)} identical {len(common) - len(diff)} different {len(diff)}")
    for k in diff[:3]:
        print("   ", ra[k], "\n   ", rb[k])
print(f"TOTAL identical {tot_same} different {tot_diff}")
