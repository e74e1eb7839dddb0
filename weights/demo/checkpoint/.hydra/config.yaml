agents:
  model:
    _target_: beso.agents.diffusion_agents.k_diffusion.score_wrappers.GCDenoiser
    _recursive_: false
    sigma_data: ${sigma_data}
    inner_model:
      _target_: beso.agents.diffusion_agents.k_diffusion.score_gpts.DiffusionGPT
      state_dim: ${obs_dim}
      action_dim: ${action_dim}
      goal_conditioned: ${goal_conditioning}
      embed_dim: ${hidden_dim}
      n_layers: ${num_hidden_layers}
      goal_seq_len: ${future_seq_length}
      obs_seq_len: ${window_size}
      sigma_vocab_size: ${n_timesteps}
      embed_pdrob: 0
      goal_drop: ${cond_mask_prob}
      attn_pdrop: ${attn_pdrop}
      resid_pdrop: ${resid_pdrop}
      time_embedding_fn:
        _target_: beso.agents.diffusion_agents.k_diffusion.utils.return_time_sigma_embedding_model
        embedding_type: Linear
        time_embed_dim: ${hidden_dim}
        device: ${device}
      n_heads: ${n_heads}
      device: ${device}
      linear_output: true
  input_encoder:
    _target_: beso.agents.input_encoders.obs_encoder.NoEncoder
    device: ${device}
    state_modality: observation
    goal_modality: goal_observation
  _target_: beso.agents.diffusion_agents.beso_agent.BesoAgent
  _recursive_: false
  optimization:
    _target_: torch.optim.AdamW
    lr: 0.001
    weight_decay: 0.0001
  obs_modalities: ${obs_modalities}
  goal_modalities: ${goal_modalities}
  target_modality: ${target_modality}
  train_method: ${train_method}
  goal_conditioned: ${goal_conditioning}
  pred_last_action_only: false
  max_train_steps: ${max_train_steps}
  num_sampling_steps: ${n_timesteps}
  sampler_type: ddim
  sigma_data: ${sigma_data}
  rho: 5.0
  sigma_min: 0.1
  sigma_max: 1.0
  sigma_sample_density_type: loglogistic
  use_ema: ${use_ema}
  decay: ${decay}
  device: ${device}
  update_ema_every_n_steps: ${update_ema_every_n_steps}
  goal_window_size: ${future_seq_length}
  window_size: ${window_size}
workspaces:
  _target_: scoreflow_demo.PointMassWorkspace
  _recursive_: false
  seed: ${seed}
  train_batch_size: 256
  eval_n_times: 100
  eval_n_steps: 60
  device: ${device}
  scale_data: ${scale_data}
  use_minmax_scaler: true
device: cpu
seed: 7
scale_data: true
future_seq_length: 1
window_size: 4
goal_conditioning: true
goal_conditional: fixed_goal_state
action_dim: 2
obs_dim: 4
hidden_dim: 64
num_hidden_layers: 2
train_method: steps
max_train_steps: 9000
obs_modalities:
- observation
goal_modalities:
- goal_observation
target_modality: action
attn_pdrop: 0.0
resid_pdrop: 0.0
n_heads: 4
use_ema: true
decay: 0.999
update_ema_every_n_steps: 1
sigma_data: 0.5
cond_mask_prob: 0.1
cond_lambda: 1
n_timesteps: 3
