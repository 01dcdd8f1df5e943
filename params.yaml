# Parameters of the pipeline. Each section is validated by pipeline/config/: a misspelt or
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

ray: {address: null, num_gpus_per_actor: 0, actors: null}   # address null: local, or RAY_ADDRESS; actors null: one per CPU
# Per-episode results of depth@ / segment@, so a killed stage resumes and new episodes are all a
# grown source computes (docs/variants.md). dir null: ~/.cache/s2-pipeline/features.
cache: {enabled: true, dir: null}

# export@<name> -> data/exports/<name>: a variant's dataset in another trainer's layout
# (docs/formats.md), to: diffusion-policy, robomimic or lerobot; rgb: false leaves the camera
# frames out. For example: rice_robomimic: {variant: rice, to: robomimic}
exports: {}

# train@<name> -> models/<name>/, evaluate@<name> -> metrics/<name>/. An experiment names its
# variant and holds two dicts, each only what differs from the defaults (the paper's recipe,
# pipeline/config/experiments.py): `train`, which train@ tracks (a new policy is evaluated
# again), and `eval`, which only evaluate@ tracks: editing it never retrains. Both must be
# present, `{}` if empty (DVC refuses a listed key that is missing). `<<: *sample` takes
# s2_rice's training keys: editing those retrains both; a key written beside it overrides it
# for that experiment only: rgb_rice, s2_rice but one key, is four lines.
experiments:
  s2_rice:                      # S²-Diffusion: mask + depth channels (the default obs)
    variant: rice
    # Short, for the sample (the default after each key):
    train: &sample
      steps: 100                # 50000
      batch_size: 16            # 64
      warmup_steps: 10          # 500
      down_dims: [64, 128, 256] # [256, 512, 1024], diffusion_policy's CNN
      image_size: [40, 40]      # null: as stored (128x128 here); the crop needs >= 33 px
    eval: {eval_on: [cereal], eval_windows: 128}  # + cereal (category transfer); default 256
  rgb_rice:                     # the RGB diffusion-policy baseline: s2_rice's recipe on RGB
    variant: rice
    train: {<<: *sample, obs: [rgb]}
    eval: {eval_on: [cereal], eval_windows: 128}
