//! Placement: a draft's values given arena offsets by lifetime ([`allocate`]), first fit over a
//! free list ([`FreeList`]); graph inputs and outputs, and what skipped steps keep for later runs,
//! live for the whole run.
//!
//! What it is for: one arena sized at load, every value on a cache line. What it must never do:
//! let a step's output overlap its inputs, or let a value kept across runs be written over.

use super::{Operands, Plan, PlanError};
use crate::native::ops::Loc;
use crate::native::ops::lowering::{Builder, DraftStep, Value, root};

/// Lifetimes and offsets: a value lives from the step that writes it to the last step that reads
/// it (or any alias of it); graph inputs and outputs live for the whole run. Offsets by first fit
/// ([`FreeList`]), 16-float aligned.
pub(super) fn allocate(
    mut b: Builder,
    inputs: &[usize],
    varying: &[usize],
    outputs: &[(String, usize)],
) -> Result<Plan, PlanError> {
    let n = b.values.len();
    let forever = usize::MAX;
    let mut last_use = vec![0usize; n];
    for (s, d) in b.steps.iter().enumerate() {
        for &v in d.ins.iter().chain(&d.temps) {
            let r = root(&b.values, v);
            last_use[r] = last_use[r].max(s);
        }
    }
    // Steps that read no varying input; what they produce for a varying step must survive the
    // runs that skip them: it is placed before the first step and never released, so no step,
    // not even one before its producer, writes over it.
    let mut kept = Vec::new();
    let mut varies = vec![false; n];
    for &v in varying {
        varies[root(&b.values, v)] = true;
    }
    let mut invariant = vec![false; b.steps.len()];
    if !varying.is_empty() {
        let mut made_by_invariant = vec![false; n];
        for (s, d) in b.steps.iter().enumerate() {
            let reads_varying = d.ins.iter().any(|&v| varies[root(&b.values, v)]);
            invariant[s] = !reads_varying;
            for &o in &d.outs {
                let r = root(&b.values, o);
                varies[r] |= reads_varying;
                made_by_invariant[r] |= !reads_varying;
            }
            if reads_varying {
                for &v in &d.ins {
                    let r = root(&b.values, v);
                    if made_by_invariant[r] && !kept.contains(&r) {
                        kept.push(r);
                    }
                }
            }
        }
        // A graph output made by skipped steps must survive as well.
        for (_, v) in outputs {
            let r = root(&b.values, *v);
            if made_by_invariant[r] && !varies[r] && !kept.contains(&r) {
                kept.push(r);
            }
        }
        for &r in &kept {
            last_use[r] = forever;
        }
    }
    for &v in inputs {
        last_use[v] = forever;
    }
    for (_, v) in outputs {
        last_use[root(&b.values, *v)] = forever;
    }
    let mut arena = FreeList::default();
    let mut index_top = 0usize;
    for &v in inputs {
        let off = arena.place(b.values[v].len());
        b.values[v].loc = Some(Loc::Arena(off));
    }
    for &v in &kept {
        let len = b.values[v].len();
        b.values[v].loc = Some(if b.values[v].int {
            index_top += len;
            Loc::Index(index_top - len)
        } else {
            Loc::Arena(arena.place(len))
        });
    }
    for s in 0..b.steps.len() {
        let temps = b.steps[s].temps.clone();
        let outs = b.steps[s].outs.clone();
        for &v in outs.iter().chain(&temps) {
            if b.values[v].alias_of.is_some() || b.values[v].loc.is_some() {
                continue;
            }
            let len = b.values[v].len();
            if b.values[v].int {
                b.values[v].loc = Some(Loc::Index(index_top));
                index_top += len;
            } else {
                let off = arena.place(len);
                b.values[v].loc = Some(Loc::Arena(off));
            }
        }
        // Free what dies here (never before this step's outputs are placed: no step writes
        // over its own inputs).
        let ins = b.steps[s].ins.clone();
        let mut dying: Vec<usize> =
            ins.iter().chain(&temps).map(|&v| root(&b.values, v)).filter(|&r| last_use[r] == s).collect();
        dying.sort_unstable();
        dying.dedup();
        for r in dying {
            if let Some(Loc::Arena(off)) = b.values[r].loc {
                arena.release(off, b.values[r].len());
            }
        }
    }
    // Values never read (outputs of a node nobody uses) were placed and released like others.
    let loc_of = |values: &[Value], v: usize| -> Loc {
        let r = root(values, v);
        values[r].loc.unwrap_or(Loc::Arena(0))
    };
    let mut steps = Vec::with_capacity(b.steps.len());
    let mut operands = Vec::with_capacity(b.steps.len());
    for d in b.steps {
        let DraftStep { name, mut step, ins, outs, temps } = d;
        step.locs(&mut |l| {
            if let Loc::Value(v) = *l {
                *l = loc_of(&b.values, v);
            }
        });
        steps.push((std::sync::Arc::from(name), step));
        operands.push(Operands { ins, outs, temps });
    }
    let io = |v: usize| (loc_of(&b.values, v), b.values[v].len());
    let name_of = |v: usize| b.names.iter().find(|&(_, &id)| id == v).map(|(n, _)| n.clone()).unwrap_or_default();
    Ok(Plan {
        invariant,
        steps,
        inputs: inputs
            .iter()
            .map(|&v| {
                let (l, len) = io(v);
                (name_of(v), l, len)
            })
            .collect(),
        outputs: outputs
            .iter()
            .map(|(name, v)| {
                let (l, len) = io(*v);
                (name.clone(), l, len)
            })
            .collect(),
        arena_len: arena.end(),
        index_len: index_top.max(1),
        consts: b.consts,
        values: b.values,
        operands,
        input_ids: inputs.to_vec(),
        output_ids: outputs.to_vec(),
    })
}

/// Offsets of the f32 arena by first fit over a sorted free list; every block is a whole number
/// of 16 floats (64 bytes), so every value starts on a cache line.
#[derive(Debug, Default)]
pub(crate) struct FreeList {
    /// Free (offset, length) blocks, sorted by offset, neighbours merged.
    free: Vec<(usize, usize)>,
    /// The arena's length so far.
    top: usize,
}

impl FreeList {
    fn align(len: usize) -> usize {
        len.max(1).div_ceil(16) * 16
    }

    /// An offset for `len` floats: the first free block that holds them, else the end.
    pub(crate) fn place(&mut self, len: usize) -> usize {
        let len = Self::align(len);
        if let Some(i) = self.free.iter().position(|&(_, l)| l >= len) {
            let (off, l) = self.free[i];
            if l == len {
                self.free.remove(i);
            } else {
                self.free[i] = (off + len, l - len);
            }
            off
        } else {
            let off = self.top;
            self.top += len;
            off
        }
    }

    /// Gives back the `len` floats at `off` (as placed).
    pub(crate) fn release(&mut self, off: usize, len: usize) {
        let len = Self::align(len);
        let free = &mut self.free;
        let at = free.partition_point(|&(o, _)| o < off);
        free.insert(at, (off, len));
        // Merge with neighbours.
        if at + 1 < free.len() && free[at].0 + free[at].1 == free[at + 1].0 {
            free[at].1 += free[at + 1].1;
            free.remove(at + 1);
        }
        if at > 0 && free[at - 1].0 + free[at - 1].1 == free[at].0 {
            free[at - 1].1 += free[at].1;
            free.remove(at);
        }
    }

    /// Floats the arena needs: the end of the highest block placed.
    pub(crate) fn end(&self) -> usize {
        self.top
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn released_blocks_are_reused_first_fit_and_merged() {
        let mut f = FreeList::default();
        let (a, b, c) = (f.place(10), f.place(20), f.place(5));
        assert_eq!((a, b, c), (0, 16, 48));
        f.release(a, 10);
        f.release(b, 20);
        // 0..48 is one free block again: 40 floats fit at 0.
        assert_eq!(f.place(40), 0);
        assert_eq!(f.place(1), 64);
        assert_eq!(f.end(), 80);
    }
}
