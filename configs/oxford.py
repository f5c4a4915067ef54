"""Cross-View Oxford RobotCar, the paper's Table 5 (orientation known), with Pi3-large.

  python train.py --config=configs/oxford.py --workdir=runs/oxford \
      --config.data_root=/data/oxford \
      --config.init.pi3_checkpoint=checkpoints/model.safetensors

prints a progress line every 50 steps (step, stage, steps/s, ETA, loss terms), writes checkpoints,
metrics.jsonl and TensorBoard events under the workdir, and ends with the localisation table on
test1, test2, test3 and the three together (overall). Oxford has no depth: the scale term counts
no sample, the translation and triplet terms train; the orientation is known, so the rotation
term is a constant. Variants: variant=tiny, ablation=nosat|nocorrection.
"""

from configs import common
from satjax.models import satmetric

OXFORD_ROOT = "data/oxford"


def get_config(arg=None):
  arg = common.parse_arg(arg, variant=("large", "tiny"), ablation="")
  large = arg.variant == "large"
  # Orientation known (the peers' protocol): C_r is the prior's heading, the truth here, and the
  # correlation searches positions at that heading alone.
  model = (satmetric.SatMetricConfig.large(satellite_input_size=518, rotation="prior") if large
           else satmetric.SatMetricConfig.tiny(satellite_input_size=126, rotation="prior"))
  c = common.skeleton(model)
  c.objective.yaw_search_steps = 1
  common.ablate(c, arg.ablation)
  c.data.image_size = (224, 336) if large else (56, 84)  # 1200x800, to multiples of 14
  # The loader resizes the 1200x800 PNGs straight to the model's size (its default is the peers'
  # 154x231, which the pipeline would then enlarge).
  images = dict(image_hw=c.data.get_ref("image_size"))
  c.data.satellite_size = 512 if large else 128
  c.data.meters_per_pixel = 0.144 if large else 0.6  # the peers' 800 map px -> 512 (73.9 m)
  c.data.num_views = 1  # single frames
  c.data.min_views = 1
  c.data.batch_size = 8
  c.data_root = OXFORD_ROOT  # the root of every split whose own root is "" (sources.source_args)
  c.train_data.oxford = dict(kind="oxford", weight=1.0, args=dict(
      root="", split="train", noise="train", epochs=100, **images))
  for split in ("test1", "test2", "test3"):
    c.eval_data[split] = dict(kind="oxford", args=dict(
        root="", split=split, noise="eval", **images))
  c.init.pi3_checkpoint = "checkpoints/model.safetensors" if large else ""
  c.model.pi3.compute_dtype = "bfloat16" if large else "float32"
  c.model.pi3.remat = large
  c.eval.protocols = ("localization",)
  c.eval.pooled = {"overall": ("test1", "test2", "test3")}  # Table 5's Overall
  c.checkpoint.every_steps = 2000
  return c
