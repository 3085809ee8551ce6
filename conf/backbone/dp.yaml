# Diffusion Policy: DDPM training, DDIM sampling (diffusers schedulers).
name: dp
num_train_timesteps: 100
num_inference_steps: 16
