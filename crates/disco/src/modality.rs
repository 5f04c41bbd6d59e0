//! What a network observes, as a flag (`--modality`) and a pipeline field (`base.modality`,
//! `dynamics.modality`): one choice for the policy and the dynamics model, each flag saying
//! what `image` means for its network.

/// The observation modality a command or a pipeline stage asks for.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModalityChoice {
    /// The simulator's state vectors (the reference's lowdim networks).
    #[default]
    State,
    /// Camera images (a policy's cameras beside its proprio state; the dynamics model's
    /// static camera through frozen DINOv2).
    Image,
}
