# Flow Matching Policy: rectified flow from Gaussian noise to the normalized action chunk.
name: fmp
num_inference_steps: 10
integrator: euler
