"""The embedded synthetic world: the whole method on this CPU, no downloads (docs/synthetic.md).

  python train.py --config=configs/synthetic.py --workdir=runs/synthetic

trains stages 1 and 2 on top of the shipped base (checkpoints/synthetic_base), printing a progress
line every 50 steps, then evaluates on test_cross_area and prints the tables and one RESULT line.
  :base       trains that base (stage 0: the tiny Pi3 with Pi3's own loss) into <workdir>/pi3;
              `--config=configs/synthetic.py:base --workdir=runs/base` reproduces the shipped one
  :smoke      a few steps of everything at the smallest sizes (what the tests run); :base,smoke
  ablation=nosat|nocorrection   the paper's Table 6 switches
"""

import os

from configs import common
from satjax.models import satmetric

# The shipped base, found from this file: train.py may run from any folder.
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BASE_CHECKPOINT = os.path.join(REPO, "checkpoints", "synthetic_base")


def get_config(arg=None):
  arg = common.parse_arg(arg, variant=("metric", "base"), smoke=False, ablation="")
  model = satmetric.SatMetricConfig.tiny(satellite_input_size=126, beta_prior=9.4,
                                         ground_only_baseline=True)
  c = common.skeleton(model)
  common.ablate(c, arg.ablation)
  c.data.image_size = (112, 224)
  c.data.satellite_size = 128
  c.data.meters_per_pixel = 0.8
  c.data.num_views = 2  # N in [1, 2]: a third view costs a third more per step and adds little here
  c.data.min_views = 1
  c.data.batch_size = 8
  # 1000 scenes rendered once each (cache), fresh GPS noise on every pass.
  c.train_data.synthetic = dict(kind="synthetic", weight=1.0, args=dict(
      split="train", num_samples=1000, seed=0, noise="train", epochs=20, cache=True))
  c.eval_data.test_cross_area = dict(kind="synthetic", args=dict(
      split="test_cross_area", num_samples=64, seed=0, noise="eval"))
  c.init.pi3_checkpoint = BASE_CHECKPOINT
  c.eval.protocols = ("video_depth", "mono_depth", "localization", "pointcloud", "ablation")
  c.eval.max_depth = 0.0  # the world's depth is exact to its horizon
  c.eval.icp_threshold = 1.0
  c.eval.pointcloud_max_points = 8000
  c.eval.result_line = True
  # Heads trained from scratch on a tiny model take 10x satjax.optim's default rates; the
  # translation regression's Huber (metres, ~6 at the start) would otherwise outweigh the scale term.
  c.optim.groups.metric.learning_rate = 1e-3
  c.optim.groups.clone.learning_rate = 1e-4
  c.objective.weights.trans = 0.1
  # The BEV keeps the facades (the splat puts them on the outlines the satellite sees as roofs): the
  # ground band [-0.5, 3] m alone cannot fix the position along a straight road
  # (bench/localization_ceiling.py). The real datasets keep the default 3 m.
  c.objective.bev_z_max = 12.0
  c.total_steps = 800
  c.log_every_steps = 50
  c.checkpoint.every_steps = 500
  if arg.variant == "base":
    c.task = "base"
    c.init.pi3_checkpoint = ""
    c.optim.stages = (("base", 1.0),)
    c.optim.param_groups = ((r"^ground/", "base"),)
    c.optim.groups = {"base": dict(stage="base", learning_rate=1e-3, warmup_fraction=0.05,
                                   final_lr_fraction=0.05, weight_decay=0.05)}
    c.data.num_views, c.data.min_views = 3, 2
    c.data.batch_size = 4
    c.total_steps = 3000  # what made checkpoints/synthetic_base (about 25 min on 2 cores)
    c.eval.protocols = ()
  if arg.smoke:
    shrink_to_smoke(c)
  return c


def shrink_to_smoke(c) -> None:
  """A few steps of everything at the smallest sizes: the smallest Pi3 that has every part."""
  c.init.pi3_checkpoint = ""
  c.model.pi3.encoder.depth = 1
  c.model.pi3.dec_depth = 2
  for head in ("point_decoder", "conf_decoder", "camera_decoder"):
    c.model.pi3[head].depth = 1
  c.model.align_blocks, c.model.align_scales = (0,), (1.0,)
  c.model.fusion_layers = 1
  c.model.satellite_input_size = 28
  c.data.image_size = (28, 56)
  c.data.satellite_size = 32
  c.data.meters_per_pixel = 3.2
  c.data.batch_size = 2
  settings = dict(image_hw=(28, 56), sat_size=32, meters_per_pixel=3.2)
  c.train_data.synthetic.args.num_samples = 16
  c.train_data.synthetic.args.settings = settings
  c.eval_data.test_cross_area.args.num_samples = 4
  c.eval.batch_size = 2
  c.eval.pointcloud_max_points = 500
  c.eval_data.test_cross_area.args.settings = settings
  c.total_steps = 4
  c.log_every_steps = 1
  c.checkpoint.every_steps = 2
