//! Data-parallel gradients on one CPU: a mini-batch split into shards, each shard's forward and backward pass on
//! its own thread, the gradients summed before one optimizer step.
//!
//! burn-flex runs each op on one core (its `rayon` feature measured slower on our small matrices, BENCHMARKS.md),
//! so whole passes are the unit of parallelism here. The trained weights depend on the shard count (float sums
//! group differently), never on how many cores run the shards.

use crate::Error;
use burn::module::Module;
use burn::optim::{GradientsAccumulator, GradientsParams};
use burn::tensor::Tensor;

/// Sum of the shards' losses and of their gradients with respect to `model`'s parameters.
///
/// `loss_of(copy, part)` must scale its part so the shard losses add up to the batch loss (divide by the whole
/// batch's normalizer, not the part's). Each thread differentiates its own copy of the parameters (`valid()` then
/// `train()`: the same parameter ids, fresh autodiff leaves), because burn's autodiff merges graphs that share leaf
/// nodes into one mutex-guarded graph and would run the shards one after the other.
pub fn sharded_backward<M, P, F>(model: &M, parts: Vec<P>, loss_of: F) -> Result<(f32, GradientsParams), Error>
where
    M: Module + Send,
    P: Send,
    F: Fn(&M, P) -> Tensor<1> + Sync,
{
    let results: Vec<Result<(f32, GradientsParams), Error>> = std::thread::scope(|s| {
        let handles: Vec<_> = parts
            .into_iter()
            .map(|part| {
                let copy = model.valid().train();
                let loss_of = &loss_of;
                s.spawn(move || {
                    let loss = loss_of(&copy, part);
                    let lv: f32 = loss.clone().into_scalar::<f32>();
                    (lv, GradientsParams::from_grads(loss.backward(), &copy))
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().map_err(|_| Error::ShardPanicked)).collect()
    });
    let mut acc = GradientsAccumulator::<M>::new();
    let mut total = 0.0f32;
    for r in results {
        let (lv, g) = r?;
        total += lv;
        acc.accumulate(model, g);
    }
    Ok((total, acc.grads()))
}

/// One shard: the single pass (the serde default of the trainers' `grad_shards`, so a config without the field
/// loads as the single-pass training it describes).
pub fn single() -> usize {
    1
}

/// `items` cut into `shards` contiguous parts of nearly equal size (fewer when there are fewer items).
pub fn split<T>(items: &[T], shards: usize) -> std::slice::Chunks<'_, T> {
    items.chunks(items.len().div_ceil(shards.clamp(1, items.len().max(1))).max(1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_covers_every_item_once_in_order() {
        let v: Vec<u32> = (0..7).collect();
        let parts: Vec<Vec<u32>> = split(&v, 3).map(<[u32]>::to_vec).collect();
        assert_eq!(parts, vec![vec![0, 1, 2], vec![3, 4, 5], vec![6]]);
        assert_eq!(split(&v, 20).count(), 7);
        assert_eq!(split(&v, 0).count(), 1);
        assert_eq!(split::<u32>(&[], 2).count(), 0);
    }
}
