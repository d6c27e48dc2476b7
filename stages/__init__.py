"""One module per pipeline stage; importing this package registers every implemented stage."""

from stages import (  # noqa: F401
    ablate,
    annotate,
    demos,
    evaluate,
    finetune_video,
    idm,
    peer,
    play,
    policy,
    pretrain,
    pretrain_video,
    synthesize,
)
