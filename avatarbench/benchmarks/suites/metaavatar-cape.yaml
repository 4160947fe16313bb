# MetaAvatar's comparison, its data-budget study and its fine-tuning-time table on CAPE itself,
# for a user who holds CAPE and SMPL (neither ships with avatarbench): MetaAvatar's split as its
# released code selects it (taconite/MetaAvatar-release: the train / test subjects of its stage-2
# config, each test subject's cloth types and actions from jobs/splits, every 5th frame first,
# budgets by list position with the middle frame for one frame, interpolation at positions 5, 15,
# 25, ... of the full-rate fine-tuning sequences; avatarbench.datasets.metaavatar_split), each
# subject posed with its own gender's SMPL model, at the `paper` presets (a GPU-scale run).
# Set CAPE_ROOT to MetaAvatar's CAPE folder (the subject folders, with cape_release/ inside it:
# minimal_body_shape/ and misc/subj_genders.pkl) and SMPL_MODELS to a folder of SMPL models
# (MetaAvatar's body_models/smpl, with male/model.pkl and female/model.pkl, or SMPL_MALE.pkl ...).
# Step by step: docs/data.md, "CAPE, if you hold it".
name: metaavatar-cape
description: MetaAvatar vs its ablations, NASA-, LEAP- and SCANimate-style baselines and reference baselines on CAPE with MetaAvatar's exact split (needs CAPE and SMPL).
dataset:
  name: cape
  root: $CAPE_ROOT
  smpl_models: $SMPL_MODELS
  protocol: metaavatar
  train_subjects: ['00032', '00096', '00127', '00145', '02474', '03223', '03284', '03331', '03383', '03394']
  test_subjects: ['00122', '00134', '00215', '03375']
  # per test subject and cloth type: fine-tuning actions, test (extrapolation) actions
  actions:
    '00122':
      shortlong:
        finetune: [ATUsquat, chicken_wings, pose_model, punching, shoulders_mill, squats, tilt_twist_left]
        test: [ballerina_spin, soccer]
      shortshort:
        finetune: [ATUsquat, basketball, chicken_wings, flying_eagle, hips, pose_model, punching,
                   shoulders_mill, squats, tilt_twist_left]
        test: [ballerina_spin, soccer, bend_back_and_front]
    '00134':
      longlong:
        finetune: [ATUsquat_trial1, athletics_trial1, badminton_trial1, ballet1_trial1, ballet2_trial1,
                   ballet3_trial1, ballet4_trial1, basketball_trial1, box_trial1, catchpick_trial1,
                   climb_trial1, club_trial1, dig_trial1, drinkeat_trial1, fashion_trial1, frisbee_trial1,
                   golf_trial1, handball_trial1, housework_trial1, lean_trial1, music_trial1, row_trial1,
                   run_trial1, shoulders_trial1, ski_trial1, slack_trial1, soccer_trial1, stepover_trial1,
                   stretch_trial1, swim_trial1, sword_trial1, twist_trial1, volleyball_trial1, walk_trial1]
        test: [ATUsquat_trial2, athletics_trial2, badminton_trial2, ballet1_trial2, ballet2_trial2,
               ballet3_trial2, ballet4_trial2, basketball_trial2, box_trial2, catchpick_trial2, climb_trial2,
               club_trial2, dig_trial2, drinkeat_trial2, frisbee_trial2, golf_trial2, handball_trial2,
               hockey_trial2, housework_trial2, lean_trial2, music_trial2, row_trial2, run_trial2,
               shoulders_trial2, ski_trial2, slack_trial2, soccer_trial2, stepover_trial2, stretch_trial2,
               swim_trial2, sword_trial2, twist_trial2, volleyball_trial2, walk_trial2]
      shortlong:
        finetune: [ATUsquat_trial1, athletics_trial1, babysit_trial1, badminton_trial1, ballet1_trial1,
                   ballet2_trial1, ballet3_trial1, ballet4_trial1, basketball_trial1, box_trial1,
                   catchpick_trial1, climb_trial1, club_trial1, comfort_trial1, dig_trial1, drinkeat_trial1,
                   fashion_trial1, frisbee_trial1, golf_trial1, handball_trial1, hockey_trial1,
                   housework_trial1, lean_trial1, row_trial1, run_trial1, shoulders_trial1, ski_trial1,
                   slack_trial1, soccer_trial1, stepover_trial1, stretch_trial1, swim_trial1, sword_trial1,
                   twist_trial1, volleyball_trial1, walk_trial1]
        test: [ATUsquat_trial2, athletics_trial2, babysit_trial2, badminton_trial2, ballet1_trial2,
               ballet2_trial2, ballet3_trial2, basketball_trial2, catchpick_trial2, climb_trial2, club_trial2,
               comfort_trial2, dig_trial2, drinkeat_trial2, fashion_trial2, golf_trial2, handball_trial2,
               hockey_trial2, housework_trial2, lean_trial2, music_trial2, row_trial2, run_trial2,
               shoulders_trial2, ski_trial2, slack_trial2, soccer_trial2, stepover_trial2, stretch_trial2,
               swim_trial2, sword_trial2, twist_trial2, volleyball_trial2, walk_trial2]
    '00215':
      jerseyshort:
        finetune: [ATUsquat, flying_eagle, hips, pose_model, punching, shoulders_mill, squats,
                   tilt_twist_left]
        test: [basketball, bend_back_and_front, soccer]
      longshort:
        finetune: [chicken_wings, pose_model, punching, shoulders_mill, squats]
        test: [bend_back_and_front, tilt_twist_left]
      shortlong:
        finetune: [chicken_wings, flying_eagle, hips, punching, shoulders_mill, squats, tilt_twist_left]
        test: [basketball, bend_back_and_front, soccer]
      poloshort:
        finetune: [ATUsquat, flying_eagle, hips, pose_model, punching, shoulders_mill, squats,
                   tilt_twist_left]
        test: [ballerina_spin, basketball, bend_back_and_front, soccer]
    '03375':
      blazerlong:
        finetune: [babysit_trial1, ballet2_trial1, basketball_trial1, box_trial1, climb_trial1, club_trial1,
                   drinkeat_trial1, golf_trial1, handball_trial1, hands_up_trial1, lean_trial1, music_trial1,
                   row_trial1, run_trial1, shoulders_trial1, stepover_trial1, stretch_trial1,
                   twist_tilt_trial1, volleyball_trial1]
        test: [babysit_trial2, ballet3_trial2, basketball_trial2, climb_trial2, club_trial2, drinkeat_trial2,
               frisbee_trial2, hands_up_trial2, lean_trial2, music_trial2, run_trial2, shoulders_trial2,
               slack_trial2, stepover_trial2, swim_trial2, twist_tilt_trial2, volleyball_trial2, walk_trial2]
      longlong:
        finetune: [ATUsquat_trial1, athletics_trial1, babysit_trial1, ballet2_trial1, basketball_trial1,
                   box_trial1, catchpick_trial1, climb_trial1, club_trial1, drinkeat_trial1, golf_trial1,
                   handball_trial1, hands_up_trial1, hockey_trial1, housework_trial1, lean_trial1,
                   music_trial1, row_trial1, run_trial1, shoulders_trial1, ski_trial1, soccer_trial1,
                   stepover_trial1, swim_trial1, twist_tilt_trial1, walk_trial1]
        test: [babysit_trial2, ballet2_trial2, basketball_trial2, box_trial2, catchpick_trial2, climb_trial2,
               club_trial2, drinkeat_trial2, frisbee_trial2, golf_trial2, handball_trial2, hands_up_trial2,
               hockey_trial2, housework_trial2, lean_trial2, music_trial2, row_trial2, run_trial2,
               shoulders_trial2, ski_trial2, swim_trial2, twist_tilt_trial2, volleyball_trial2, walk_trial2]
protocol: metaavatar-cape-v1
# the official reconstruction grid (256 samples a side over about 2.2 m), every component kept
extraction: {spacing_cm: 0.85, components: all, coarse: 8}
# every method that learns skinning weights learns them from scratch, as the papers
priors: {skinning_body_prior: false}
methods:
  - {name: metaavatar, preset: paper}
  - {name: mlp, preset: paper}
  - {name: posenc, preset: paper}
  - {name: siren, preset: paper}
  - {name: nasa, preset: paper}
  - {name: leap, preset: paper}
  - {name: scanimate, preset: paper}
  - {name: body-lbs, preset: paper}
  - {name: nearest-frame, preset: paper}
  - {name: gt-oracle, preset: paper}
budgets: [all, every-2, every-5, every-10, every-20, one-per-sequence]
seeds: [0]
eval_splits: [interpolation, extrapolation]
tables:
  - name: comparison
    title: Method comparison (fine-tuning on every frame), interpolation and extrapolation
    rows: method
    columns: split
    metrics: [chamfer_cm, p2s_cm, normal_consistency, iou]
    where: {budget: all}
    perceptual: true  # a PS column once `avatarbench study score` stored a study of this suite
    fit_time: true    # each row's median fitting seconds per cell, beside its scores
  - name: budgets-interpolation
    title: Data budget (which fine-tuning frames are kept), interpolation
    rows: method
    columns: budget
    metrics: [chamfer_cm, p2s_cm, normal_consistency]
    where: {split: interpolation}
    plot: budget
  - name: budgets-extrapolation
    title: Data budget (which fine-tuning frames are kept), extrapolation
    rows: method
    columns: budget
    metrics: [chamfer_cm, p2s_cm, normal_consistency]
    where: {split: extrapolation}
    plot: budget
  - name: timing
    reported: metaavatar-finetune-hours
    title: Fine-tuning time (s) per subject/cloth-type combination, every frame (supplementary Table 1)
    source: timings
    rows: method
    columns: subject_cloth
    metrics: [fit_s]
    where: {budget: all}
