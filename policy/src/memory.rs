//! The encoded observation that the decoders and the critics attend to (docs/METHOD.md §1): goal
//! and observation tokens per row, and the privileged cost-to-go patch (docs/METHOD.md §3).

use candle_core::Tensor;

use crate::config::PolicyError;

/// An encoded observation: the goal token and the observation tokens, one row per state or
/// candidate. The time token is added per step by
/// [`Policy::epsilon`](crate::model::Policy::epsilon).
#[derive(Debug, Clone)]
pub struct Memory {
    /// [N, 1, d_model]; zeros for the no-goal branch (docs/METHOD.md §1).
    goal: Tensor,
    /// [N, obs_tokens, d_model].
    obs: Tensor,
    /// [N, cost_to_go::CELLS]: the privileged patch a critic may read in training
    /// (docs/METHOD.md §3, "Privileged input"); the policy's networks never read it.
    cost_to_go: Option<Tensor>,
}

impl Memory {
    /// Goal tokens [N, 1, d_model] and observation tokens [N, obs_tokens, d_model], without the
    /// privileged patch (what the policy's encoders produce).
    pub(crate) fn new(goal: Tensor, obs: Tensor) -> Memory {
        Memory {
            goal,
            obs,
            cost_to_go: None,
        }
    }

    /// The goal tokens, [N, 1, d_model].
    pub(crate) fn goal(&self) -> &Tensor {
        &self.goal
    }

    /// The observation tokens, [N, obs_tokens, d_model].
    pub(crate) fn obs(&self) -> &Tensor {
        &self.obs
    }

    /// Rows (states or candidates).
    pub fn len(&self) -> usize {
        self.obs.dims()[0]
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The same observations with the goal token replaced by zeros in embedding space
    /// (the goal-agnostic branch, docs/METHOD.md §1).
    pub fn without_goal(&self) -> Result<Memory, PolicyError> {
        Ok(Memory {
            goal: self.goal.zeros_like()?,
            obs: self.obs.clone(),
            cost_to_go: self.cost_to_go.clone(),
        })
    }

    /// Rows picked by `index` ([M] u32): repeats one encoding for many candidates.
    pub fn select(&self, index: &Tensor) -> Result<Memory, PolicyError> {
        Ok(Memory {
            goal: self.goal.index_select(index, 0)?,
            obs: self.obs.index_select(index, 0)?,
            cost_to_go: self
                .cost_to_go
                .as_ref()
                .map(|c| c.index_select(index, 0))
                .transpose()?,
        })
    }

    /// Each row repeated `n` times in place (row b becomes rows b*n .. b*n + n).
    pub fn repeat_interleave(&self, n: usize) -> Result<Memory, PolicyError> {
        let rows = u32::try_from(self.len() * n)
            .map_err(|_| PolicyError::InvalidRequest("too many candidates".into()))?;
        let n32 = u32::try_from(n.max(1))
            .map_err(|_| PolicyError::InvalidRequest("too many candidates".into()))?;
        let index: Vec<u32> = (0..rows).map(|i| i / n32).collect();
        let index = Tensor::from_vec(index, rows as usize, self.obs.device())?;
        self.select(&index)
    }

    /// Rows `start .. start + len`.
    pub fn narrow(&self, start: usize, len: usize) -> Result<Memory, PolicyError> {
        Ok(Memory {
            goal: self.goal.narrow(0, start, len)?,
            obs: self.obs.narrow(0, start, len)?,
            cost_to_go: self
                .cost_to_go
                .as_ref()
                .map(|c| c.narrow(0, start, len))
                .transpose()?,
        })
    }

    /// The rows of several memories stacked.
    pub fn cat(parts: &[&Memory]) -> Result<Memory, PolicyError> {
        let goals: Vec<&Tensor> = parts.iter().map(|m| &m.goal).collect();
        let obs: Vec<&Tensor> = parts.iter().map(|m| &m.obs).collect();
        let patches: Option<Vec<&Tensor>> = parts.iter().map(|m| m.cost_to_go.as_ref()).collect();
        Ok(Memory {
            goal: Tensor::cat(&goals, 0)?,
            obs: Tensor::cat(&obs, 0)?,
            cost_to_go: patches.map(|p| Tensor::cat(&p, 0)).transpose()?,
        })
    }

    /// The same rows with the privileged cost-to-go patch of each ([N, CELLS]).
    pub fn with_cost_to_go(mut self, patch: Tensor) -> Result<Memory, PolicyError> {
        let expected = [self.len(), crate::cost_to_go::CELLS];
        if patch.dims() != expected {
            return Err(PolicyError::Shape {
                what: "cost-to-go patch",
                expected: format!("{expected:?}"),
                got: patch.dims().to_vec(),
            });
        }
        self.cost_to_go = Some(patch);
        Ok(self)
    }

    /// The privileged patch, when the rows carry one.
    pub fn cost_to_go(&self) -> Option<&Tensor> {
        self.cost_to_go.as_ref()
    }

    /// [goal; observation] tokens, [N, 1 + obs_tokens, d_model]: what the critics attend to.
    pub fn tokens(&self) -> Result<Tensor, PolicyError> {
        Ok(Tensor::cat(&[&self.goal, &self.obs], 1)?)
    }

    /// The same memory cut off from the graph (frozen encoders in RL).
    pub fn detach(&self) -> Memory {
        Memory {
            goal: self.goal.detach(),
            obs: self.obs.detach(),
            cost_to_go: self.cost_to_go.clone(),
        }
    }
}
