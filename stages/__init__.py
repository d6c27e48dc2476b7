"""One module per pipeline stage; importing this package registers every implemented stage."""

from stages import annotate, demos, evaluate, finetune_video, idm, play, policy, pretrain, synthesize  # noqa: F401
