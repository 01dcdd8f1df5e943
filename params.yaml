# Parameters of the pipeline. Each section is validated by pipeline/config.py: a misspelt or
# unknown key is an error. Names under sources / variants / experiments become paths:
# lower-case letters, digits, '_' and '-'.

models:                 # the three feature models; the stages load them from `dir`
  dir: weights          # weights/detector, weights/segmenter, weights/depth (dvc.yaml tracks them)
  # What `s2 models download --dir weights` fetches (`s2 models tiny weights`: smoke models).
  detector: {id: IDEA-Research/grounding-dino-tiny, revision: main}
  segmenter: {id: facebook/sam2.1-hiera-tiny, revision: main}
  depth: {id: depth-anything/Depth-Anything-V2-Small-hf, revision: main}

sources:                # one import@<name> stage each -> data/imported/<name>.zarr
  scoop_rice:
    kind: hdf5
    path: data/raw/scoop_rice.hdf5
    cameras: [robot0_eye_in_hand_image, robot0_agentview_left_image]
  scoop_cereal:
    kind: hdf5
    path: data/raw/scoop_cereal.hdf5
    cameras: [robot0_eye_in_hand_image, robot0_agentview_left_image]
  scoop_bags:           # teleoperation bags, one per episode, resampled to a fixed rate
    kind: bags
    path: data/raw/scoop_bags
    fps: 10
    image_topic: /camera/color/image_raw
    image_key: robot0_eye_in_hand_image
    state_topic: /franka/joint_states
    action_topic: /servo/ee_velocity_cmd

depth: {normalize: frame, batch_size: 8}          # depth@<source>: per frame, as deployed
segment: {box_threshold: 0.35, text_threshold: 0.25, fuse: max, batch_size: 8}

variants:               # a variant = a source seen through a prompt
  rice: {source: scoop_rice, prompt: "rice. bowl."}
  cereal: {source: scoop_cereal, prompt: "cereal. bowl."}

ray: {address: null, num_gpus_per_actor: 0, actors: 1}   # null: local, or RAY_ADDRESS

# train@<name> -> models/<name>/, evaluate@<name> -> metrics/<name>/. DVC needs every key the
# train stage lists present here (dvc.yaml lists each training key, so that editing eval_on
# never retrains); the comments give the defaults where a key is left out elsewhere.
experiments:
  s2_rice:                      # S²-Diffusion: mask + depth channels
    variant: rice
    obs: [mask, depth]
    eval_on: [cereal]           # evaluate@ also on these variants (category transfer)
    camera: null                # null: the dataset's first camera (the wrist camera here)
    lowdim: null                # null: every low-dim array
    horizon: 16
    n_obs_steps: 2
    n_action_steps: 8
    val_ratio: 0.1              # used where the source has no train/valid filter keys
    seed: 0
    steps: 100                  # short, for the sample (the paper trains far longer)
    batch_size: 16
    lr: 1.0e-4
    warmup_steps: 10            # the paper: 500
    down_dims: [64, 128, 256]   # diffusion_policy's CNN: [256, 512, 1024]
    kernel_size: 5
    n_groups: 8
    step_embed_dim: 128
    image_size: [40, 40]        # [H, W] (null: as stored, 128x128 here); the crop needs >= 33 px
    crop: 0.9                   # random crops of 0.9 x the side in training, centred after
    pool: keypoints             # image features: spatial-softmax keypoints, or avg
    resnet_widths: [64, 128, 256, 512]  # the encoder's stages: ResNet-18
    inference_steps: 16         # DDIM steps when sampling
    eval_windows: 128           # windows evaluated per set (evenly spaced); null: all
  rgb_rice:                      # the RGB diffusion-policy baseline
    variant: rice
    obs: [rgb]
    eval_on: [cereal]           # evaluate@ also on these variants (category transfer)
    camera: null                # null: the dataset's first camera (the wrist camera here)
    lowdim: null                # null: every low-dim array
    horizon: 16
    n_obs_steps: 2
    n_action_steps: 8
    val_ratio: 0.1              # used where the source has no train/valid filter keys
    seed: 0
    steps: 100                  # short, for the sample (the paper trains far longer)
    batch_size: 16
    lr: 1.0e-4
    warmup_steps: 10            # the paper: 500
    down_dims: [64, 128, 256]   # diffusion_policy's CNN: [256, 512, 1024]
    kernel_size: 5
    n_groups: 8
    step_embed_dim: 128
    image_size: [40, 40]        # [H, W] (null: as stored, 128x128 here); the crop needs >= 33 px
    crop: 0.9                   # random crops of 0.9 x the side in training, centred after
    pool: keypoints             # image features: spatial-softmax keypoints, or avg
    resnet_widths: [64, 128, 256, 512]  # the encoder's stages: ResNet-18
    inference_steps: 16         # DDIM steps when sampling
    eval_windows: 128           # windows evaluated per set (evenly spaced); null: all
