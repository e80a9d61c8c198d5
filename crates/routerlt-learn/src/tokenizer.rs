//! Word-level tokenizer for the language instruction ℓ, built from a dataset's task strings and stored with the
//! generalist's checkpoint (`tokenizer.json`).
//!
//! SmolVLA tokenizes ℓ with its VLM's subword tokenizer; our embedded generalist is trained from scratch on a few
//! dozen instruction templates, so a word vocabulary is exact and tiny. Text is lower-cased and split on anything
//! that is not a letter or digit; an unknown word maps to [`Tokenizer::UNK`] (an instruction with a new object
//! name still encodes, it just carries less information), and sequences are padded with [`Tokenizer::PAD`] to a
//! fixed length so the prefix has a static shape.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// A word vocabulary with a fixed maximum sequence length.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Tokenizer {
    /// Vocabulary, index = token id. `vocab[0] = "<pad>"`, `vocab[1] = "<unk>"`.
    vocab: Vec<String>,
    /// Tokens per instruction (longer instructions are truncated).
    max_len: usize,
}

/// Split text into lower-case words.
fn words(text: &str) -> impl Iterator<Item = String> + '_ {
    text.split(|c: char| !c.is_alphanumeric()).filter(|w| !w.is_empty()).map(str::to_lowercase)
}

impl Tokenizer {
    /// Id of the padding token.
    pub const PAD: u32 = 0;
    /// Id of the unknown-word token.
    pub const UNK: u32 = 1;

    /// Build a vocabulary from task strings. Words are sorted so the vocabulary does not depend on dataset order;
    /// `max_len` defaults to the longest task when `None`.
    pub fn build<'a>(tasks: impl IntoIterator<Item = &'a str>, max_len: Option<usize>) -> Self {
        let mut seen = BTreeMap::new();
        let mut longest = 0;
        for t in tasks {
            let mut n = 0;
            for w in words(t) {
                seen.insert(w, ());
                n += 1;
            }
            longest = longest.max(n);
        }
        let mut vocab = vec!["<pad>".to_string(), "<unk>".to_string()];
        vocab.extend(seen.into_keys());
        Self { vocab, max_len: max_len.unwrap_or(longest).max(1) }
    }

    /// Vocabulary size.
    pub fn vocab_size(&self) -> usize {
        self.vocab.len()
    }

    /// Tokens per encoded instruction.
    pub fn max_len(&self) -> usize {
        self.max_len
    }

    /// Validate a deserialized tokenizer (reserved tokens in place, words sorted and unique, `max_len ≥ 1`).
    pub fn validate(&self) -> Result<(), crate::Error> {
        use crate::Error;
        if self.vocab.len() < 2 || self.vocab[0] != "<pad>" || self.vocab[1] != "<unk>" {
            return Err(Error::config("vocab", "vocab must start with \"<pad>\", \"<unk>\""));
        }
        // Encoding binary-searches the words, so they must be strictly sorted (which also rules out duplicates).
        if let Some(w) = self.vocab[2..].windows(2).find(|w| w[0] >= w[1]) {
            return Err(Error::config(
                "vocab",
                format!("vocab words must be strictly sorted and unique (`{}` before `{}`)", w[0], w[1]),
            ));
        }
        if self.max_len == 0 {
            return Err(Error::config("max_len", "max_len must be ≥ 1"));
        }
        Ok(())
    }

    /// Encode an instruction into exactly [`Self::max_len`] ids (padded with PAD, truncated if longer).
    pub fn encode(&self, text: &str) -> Vec<u32> {
        let mut out: Vec<u32> = words(text)
            .take(self.max_len)
            // Ids 0/1 are the reserved tokens; the sorted words start at 2, so search the tail.
            .map(|w| self.vocab[2..].binary_search(&w).map(|i| i as u32 + 2).unwrap_or(Self::UNK))
            .collect();
        out.resize(self.max_len, Self::PAD);
        out
    }

    /// Words of an id sequence (PAD dropped), for debugging.
    pub fn decode(&self, ids: &[u32]) -> String {
        ids.iter()
            .filter(|&&i| i != Self::PAD)
            .map(|&i| self.vocab.get(i as usize).map_or("<unk>", String::as_str))
            .collect::<Vec<_>>()
            .join(" ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn encodes_known_words_and_pads() {
        let t = Tokenizer::build(["pick up the butter and place it in the basket", "pick up the milk"], None);
        assert_eq!(t.max_len(), 10);
        let ids = t.encode("Pick up the MILK!");
        assert_eq!(ids.len(), 10);
        assert_eq!(t.decode(&ids), "pick up the milk");
        assert!(ids[4..].iter().all(|&i| i == Tokenizer::PAD));
        assert!(t.validate().is_ok());
    }

    #[test]
    fn unknown_words_map_to_unk_and_long_text_truncates() {
        let t = Tokenizer::build(["a b"], Some(3));
        assert_eq!(t.encode("a zebra b c d"), vec![2, Tokenizer::UNK, 3]);
    }

    #[test]
    fn vocabulary_does_not_depend_on_task_order() {
        let a = Tokenizer::build(["x y", "z w"], None);
        let b = Tokenizer::build(["z w", "x y"], None);
        assert_eq!(a, b);
    }

    #[test]
    fn validate_rejects_broken_vocab() {
        let bad: Tokenizer = serde_json::from_str(r#"{"vocab":["<pad>","<unk>","a","a"],"max_len":2}"#).unwrap();
        assert!(bad.validate().unwrap_err().to_string().contains("unique"));
        let bad: Tokenizer = serde_json::from_str(r#"{"vocab":["a"],"max_len":2}"#).unwrap();
        assert!(bad.validate().is_err());
    }

    proptest! {
        #[test]
        fn encode_has_fixed_length_and_valid_ids(s in ".{0,80}") {
            let t = Tokenizer::build(["pick up the tomato sauce", "place it in the basket"], Some(6));
            let ids = t.encode(&s);
            prop_assert_eq!(ids.len(), 6);
            prop_assert!(ids.iter().all(|&i| (i as usize) < t.vocab_size()));
        }
    }
}
