# @package _global_
# The paper's real-robot task: a Unitree Z1 arm picks a strawberry, seen by a fixed ZED 2i
# (agent view, 720x1280) and a wrist RealSense D405 (in-hand, 480x848). 10 teleoperated
# demonstrations, recorded in rosbags, are imported (not simulated) with
#   python -m synih.data.import_bag BAG [BAG ...] --calib calib.yaml --size 180 320 \
#       --out ${data.root}/strawberry/demos.hdf5
# which resizes both cameras bilinearly to 180x320 and applies the calibration chain.
# Paper settings: obs horizon 1, prediction horizon 32, UNet down dims (256, 512, 1024) (the
# default in config.yaml, so not repeated), NVS fine-tuned at 256x256 (nvs=zeronvs's image_size):
#   python train.py task=strawberry profile=paper nvs=zeronvs nvs.checkpoint=/path/to/zeronvs.ckpt
# then deploy with a Robot of the arm (docs/real_robot.md). Global package because one policy
# setting differs from the paper's simulated tasks (obs horizon 2); a profile still resizes it.
task:
  name: strawberry
  env_name: null        # no simulator: stage=collect refuses and points to the import
  robot: UnitreeZ1
  pred_horizon: 32
  image_hw: [180, 320]  # policy input (H, W) = the imported images' size (import_bag --size)
policy:
  obs_horizon: 1
