# Session 16 research (MODEL_CARD "Session 16"): are the simulator's textures why keypoint
# matches die beyond 0.5 m? Real photographs for the walls, to find out.
#
# Input: the scikit-image wheel's bundled sample photos (fetched from PyPI; not committed):
#   pip download --no-deps scikit-image==0.26.0 -d /tmp/skw
#   unzip -o -q /tmp/skw/scikit_image-*.whl 'skimage/data/*' -d /tmp/skw/ph
#   python3 -m pip install pillow numpy
#   python3 scripts/research/photo_walls/make_crops.py /tmp/skw/ph/skimage/data /tmp/photos64.bin
# Output: N x 64 x 64 x 3 uint8 (sRGB, row-major), one crop per 128x128 block of each photo
# (downsampled to the atlas's 64x64) plus each whole photo: 417 crops.
# Then, with photo_walls.patch applied (`git apply`, a measurement switch, not a feature):
#   KPRL_PHOTO_WALLS=/tmp/photos64.bin cargo run --release --example relative_pose -- --near 0.5
# gives every 1 m of wall its own photograph; KPRL_PHOTO_BIN=/tmp/photos64.bin makes the
# posters photographs, KPRL_POSTER_MULT=6 hangs six times as many.
import glob, sys
import numpy as np
from PIL import Image

src, out = sys.argv[1], sys.argv[2]
names = ['astronaut', 'brick', 'camera', 'chelsea', 'coffee', 'color', 'grass', 'gravel',
         'motorcycle_left', 'motorcycle_right', 'coins', 'page', 'text', 'ihc', 'logo', 'moon',
         'cell', 'horse', 'clock_motion', 'retina', 'rocket', 'hubble_deep_field']
crops = []
for n in names:
    im = Image.open(glob.glob(f'{src}/{n}.*')[0]).convert('RGB')
    a = np.asarray(im)
    h, w, _ = a.shape
    for y in range(0, h - 127, 128):
        for x in range(0, w - 127, 128):
            crops.append(np.asarray(Image.fromarray(a[y:y + 128, x:x + 128]).resize((64, 64), Image.LANCZOS)))
    crops.append(np.asarray(im.resize((64, 64), Image.LANCZOS)))
arr = np.stack(crops).astype(np.uint8)
arr.tofile(out)
print(arr.shape[0], 'crops ->', out)
