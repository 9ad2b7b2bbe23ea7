"""--track: the run mirrored to Weights & Biases (an optional dependency, imported only with --track).

The W&B run's id is kept in the run folder (wandb_id), so a --resume continues the same W&B run.
"""

import os
import secrets
from dataclasses import asdict


def start_tracking(args, algo: str, run_dir: str):
    """A Weights & Biases run that mirrors every TensorBoard scalar (sync_tensorboard, so it must
    start before the SummaryWriter); the same W&B run again when the folder has one (--resume)."""
    import wandb

    id_path = os.path.join(run_dir, "wandb_id")
    if os.path.exists(id_path):
        with open(id_path) as f:
            run_id = f.read().strip()
    else:
        run_id = secrets.token_hex(4)  # not the seeded generators (wandb 0.31 has no wandb.util.generate_id)
        with open(id_path, "w") as f:
            f.write(run_id)
    return wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True,
                      config={**asdict(args), "algo": algo}, name=os.path.basename(run_dir), dir=run_dir,
                      save_code=True, id=run_id, resume="allow")


def track_new_videos(tracker, video_dir: str, logged: set):
    """--track with --capture-video: send the MP4s finished since the last call (utils.video)."""
    import wandb

    for name in sorted(os.listdir(video_dir)) if os.path.isdir(video_dir) else []:
        if name.endswith(".mp4") and name not in logged:
            tracker.log({"videos/eval": wandb.Video(os.path.join(video_dir, name), format="mp4")})
            logged.add(name)
