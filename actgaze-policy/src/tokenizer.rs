//! A word-level tokenizer over task instructions, serializable so that it travels with a
//! checkpoint.
//!
//! Words are the maximal runs of ASCII letters and digits, lowercased. The vocabulary is the
//! sorted set of words of the instructions it was fitted on, after the two special ids
//! [`Tokenizer::PAD`] and [`Tokenizer::UNK`], so fitting is deterministic and independent of the
//! order of the instructions. Encoded sequences are truncated or right-padded to `max_len`.

use std::collections::BTreeSet;

use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};

/// Instruction token ids with their padding mask.
#[derive(Debug, Clone)]
pub struct LanguageTokens {
    /// Token ids `[batch, len]`.
    pub ids: Tensor<2, Int>,
    /// `[batch, len]`, `true` at padding positions (never attended to).
    pub padding: Tensor<2, Bool>,
}

impl LanguageTokens {
    /// Repeats the batch `times` times as whole blocks (`[b0, b1, b0, b1, ...]`), the layout in
    /// which Stage II stacks its intervention variants.
    pub fn repeat_batch(&self, times: usize) -> Self {
        LanguageTokens {
            ids: self.ids.clone().repeat_dim(0, times),
            padding: self.padding.clone().repeat_dim(0, times),
        }
    }
}

/// Word-level tokenizer with a fixed vocabulary.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Tokenizer {
    /// Words; the id of `vocab[i]` is `i + 2`.
    vocab: Vec<String>,
    /// Length every encoded instruction is padded or truncated to.
    max_len: usize,
}

/// One encoded instruction.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Encoded {
    /// Token ids, `max_len` of them.
    pub ids: Vec<i64>,
    /// `true` where the position is padding.
    pub padding: Vec<bool>,
}

fn words(text: &str) -> impl Iterator<Item = String> + '_ {
    text.split(|c: char| !c.is_ascii_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(str::to_ascii_lowercase)
}

impl Tokenizer {
    /// Padding id.
    pub const PAD: i64 = 0;
    /// Id of words outside the vocabulary.
    pub const UNK: i64 = 1;

    /// Fits the vocabulary on `instructions`.
    pub fn fit<S: AsRef<str>>(instructions: &[S], max_len: usize) -> Self {
        let set: BTreeSet<String> = instructions
            .iter()
            .flat_map(|s| words(s.as_ref()))
            .collect();
        Tokenizer {
            vocab: set.into_iter().collect(),
            max_len,
        }
    }

    /// Vocabulary size including the special ids (the embedding table's row count).
    pub fn vocab_size(&self) -> usize {
        self.vocab.len() + 2
    }

    /// Encoded length.
    pub fn max_len(&self) -> usize {
        self.max_len
    }

    /// The id of one word (already lowercased), [`Tokenizer::UNK`] when unknown.
    pub fn id(&self, word: &str) -> i64 {
        match self.vocab.binary_search_by(|w| w.as_str().cmp(word)) {
            Ok(i) => i as i64 + 2,
            Err(_) => Self::UNK,
        }
    }

    /// Encodes one instruction, truncating to `max_len` words and padding the rest.
    pub fn encode(&self, text: &str) -> Encoded {
        let mut ids: Vec<i64> = words(text)
            .take(self.max_len)
            .map(|w| self.id(&w))
            .collect();
        let mut padding = vec![false; ids.len()];
        ids.resize(self.max_len, Self::PAD);
        padding.resize(self.max_len, true);
        Encoded { ids, padding }
    }

    /// Encodes a batch of instructions into tensors.
    ///
    /// # Shapes
    /// - output ids and padding: `[batch, max_len]`
    pub fn encode_batch<S: AsRef<str>>(&self, texts: &[S], device: &Device) -> LanguageTokens {
        let b = texts.len();
        let (mut ids, mut padding) = (Vec::with_capacity(b * self.max_len), Vec::new());
        for t in texts {
            let e = self.encode(t.as_ref());
            ids.extend(e.ids);
            padding.extend(e.padding);
        }
        LanguageTokens {
            ids: Tensor::<2, Int>::from_data(TensorData::new(ids, [b, self.max_len]), device),
            padding: Tensor::<2, Bool>::from_data(
                TensorData::new(padding, [b, self.max_len]),
                device,
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vocabulary_is_sorted_and_independent_of_order() {
        let a = Tokenizer::fit(&["Insert the straw", "plug the connector"], 6);
        let b = Tokenizer::fit(&["plug the connector", "insert  the STRAW!"], 6);
        assert_eq!(a, b);
        assert_eq!(a.vocab, ["connector", "insert", "plug", "straw", "the"]);
        assert_eq!(a.vocab_size(), 7);
    }

    #[test]
    fn unknown_words_map_to_unk_and_padding_fills_the_rest() {
        let t = Tokenizer::fit(&["insert the straw"], 5);
        let e = t.encode("insert the hose");
        assert_eq!(
            e.ids,
            vec![t.id("insert"), t.id("the"), Tokenizer::UNK, 0, 0]
        );
        assert_eq!(e.padding, vec![false, false, false, true, true]);
        assert_ne!(t.id("insert"), Tokenizer::UNK);
    }

    #[test]
    fn long_instructions_are_truncated() {
        let t = Tokenizer::fit(&["a b c d e f"], 3);
        let e = t.encode("a b c d e f");
        assert_eq!(e.ids.len(), 3);
        assert!(e.padding.iter().all(|p| !p));
    }

    #[test]
    fn serde_round_trips() {
        let t = Tokenizer::fit(&["insert the straw into the cup"], 8);
        let back: Tokenizer =
            serde_json::from_str(&serde_json::to_string(&t).expect("ser")).expect("de");
        assert_eq!(back, t);
    }
}
