# Research: are the simulator's textures why keypoint
# matches die beyond 0.5 m? Photographs on the walls, to find out.
#
# Input: the sample images bundled in the scikit-image wheel (fetched from PyPI; not committed):
#   pip download --no-deps scikit-image==0.26.0 -d /tmp/skw
#   unzip -o -q /tmp/skw/scikit_image-*.whl 'skimage/data/*' -d /tmp/skw/ph
#   python3 -m pip install pillow numpy
#   python3 research/scripts/photo_walls/make_crops.py /tmp/skw/ph/skimage/data \
#       /tmp/photos64.bin /tmp/photos64_native.bin
# Outputs, N x 64 x 64 x 3 uint8 (sRGB, row-major):
# - photos64.bin: one crop per 128x128 block of each of 22 images (mostly photographs, a few
#   graphics and text scans), downsampled to 64x64, plus each whole image: 417 crops;
# - photos64_native.bin: every 64x64 block of the 16 photographs at their own resolution,
#   flat blocks (std <= 8) left out: 1,313 crops.
# Then, with photo_walls.patch applied (`git apply`; measurement switches, not features):
#   KPRL_PHOTO_WALLS=/tmp/photos64.bin cargo run --release --example relative_pose -- --near 0.5
#     every 1 m block of floor shows one crop (64 texels/m) on the walls it faces;
#   KPRL_PHOTO_DENSE=/tmp/photos64_native.bin ...
#     every 0.5 m x 0.5 m of wall its own crop (128 texels/m), nothing repeats by design;
#   KPRL_PHOTO_BIN=/tmp/photos64.bin: the posters are crops; KPRL_POSTER_MULT=6: six times
#     as many posters.
import glob, sys
import numpy as np
from PIL import Image

src, out, out_native = sys.argv[1], sys.argv[2], sys.argv[3]
load = lambda n: Image.open(glob.glob(f'{src}/{n}.*')[0]).convert('RGB')
names = ['astronaut', 'brick', 'camera', 'chelsea', 'coffee', 'color', 'grass', 'gravel',
         'motorcycle_left', 'motorcycle_right', 'coins', 'page', 'text', 'ihc', 'logo', 'moon',
         'cell', 'horse', 'clock_motion', 'retina', 'rocket', 'hubble_deep_field']
crops = []
for n in names:
    im = load(n)
    a = np.asarray(im)
    h, w, _ = a.shape
    for y in range(0, h - 127, 128):
        for x in range(0, w - 127, 128):
            crops.append(np.asarray(Image.fromarray(a[y:y + 128, x:x + 128]).resize((64, 64), Image.LANCZOS)))
    crops.append(np.asarray(im.resize((64, 64), Image.LANCZOS)))
np.stack(crops).astype(np.uint8).tofile(out)
photos = ['astronaut', 'brick', 'camera', 'chelsea', 'coffee', 'grass', 'gravel',
          'motorcycle_left', 'motorcycle_right', 'coins', 'ihc', 'moon', 'cell', 'retina',
          'rocket', 'hubble_deep_field']
native = []
for n in photos:
    a = np.asarray(load(n))
    h, w, _ = a.shape
    for y in range(0, h - 63, 64):
        for x in range(0, w - 63, 64):
            c = a[y:y + 64, x:x + 64]
            if c.std() > 8:  # flat blocks (sky, black background) carry nothing to match
                native.append(c)
np.stack(native).astype(np.uint8).tofile(out_native)
print(len(crops), 'crops ->', out, ';', len(native), 'native crops ->', out_native)
