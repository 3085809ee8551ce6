name: zeronvs
checkpoint: null   # path to the user's zeronvs.ckpt (never downloaded)
