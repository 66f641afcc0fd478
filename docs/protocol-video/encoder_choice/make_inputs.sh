#!/bin/bash
# the video study's inputs, rendered without shadows and with --lite-render
set -e
cd /work/study2
B=/work/main/benchmarks
for t in door-close-v3 button-press-v3 window-open-v3 door-unlock-v3; do
  python $B/expert_video.py --task $t --out inputs/$t.mp4 --no-shadows --lite-render
  orca-torch demos import inputs/$t.mp4 --task $t --size 64 --out inputs/$t.pt
done
for obj in episode batch; do
  orca-torch encoder train --task door-close-v3 --demo inputs/door-close-v3.pt --out enc_choice/door-close-v3-$obj.pt --objective $obj --no-shadows --lite-render --no-progress --threads 2
  python $B/frame_ranking.py --tasks door-close-v3 --encoders trained --trained "enc_choice/door-close-v3-$obj.pt" --demo "inputs/{task}.pt" --video "inputs/{task}.mp4" --no-shadows --lite-render --out enc_choice/ranking-$obj.json
done
cp enc_choice/door-close-v3-episode.pt encoders/door-close-v3.pt
for t in button-press-v3 window-open-v3 door-unlock-v3; do
  orca-torch encoder train --task $t --demo inputs/$t.pt --out encoders/$t.pt --no-shadows --lite-render --no-progress --threads 2
done
python $B/frame_ranking.py --tasks door-close-v3 button-press-v3 window-open-v3 door-unlock-v3 --trained "encoders/{task}.pt" --demo "inputs/{task}.pt" --video "inputs/{task}.mp4" --no-shadows --lite-render --experts 3 --randoms 3 --out ranking.json
echo ALL DONE
