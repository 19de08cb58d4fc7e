//! CLIP's byte-level BPE tokenizer, through Hugging Face's `tokenizers` crate. A diffusers
//! `tokenizer/` folder holds either `tokenizer.json` (read as it is) or, as SD 2.1's does, the
//! slow tokenizer's `vocab.json` and `merges.txt`; for those the fast tokenizer is assembled
//! the way transformers converts CLIP's (NFC, whitespace runs to one space, lower case; CLIP's
//! word pattern; byte-level symbols; BPE with the `</w>` end-of-word suffix; start and end
//! tokens around the text). Prompts are padded to the text encoder's 77 positions with the
//! folder's pad token (`!` for SD 2.x, the end token for SD 1.x) and cut to fit if longer.

use super::error::SdError;
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use tokenizers::Tokenizer;

pub(crate) const START_TOKEN: &str = "<|startoftext|>";
pub(crate) const END_TOKEN: &str = "<|endoftext|>";

pub struct ClipTokenizer {
    tokenizer: Tokenizer,
    pub start_id: u32,
    pub end_id: u32,
    pub pad_id: u32,
    pub max_length: usize,
}

fn file_err(path: &Path, message: impl Into<String>) -> SdError {
    SdError::File { path: path.to_path_buf(), message: message.into() }
}

fn read_json(path: &Path) -> Result<Option<Value>, SdError> {
    if !path.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(path).map_err(|e| file_err(path, e.to_string()))?;
    serde_json::from_str(&text).map(Some).map_err(|e| file_err(path, format!("not JSON: {e}")))
}

/// A special-token entry, written either as a string or as `{"content": ...}`.
fn token_name(value: Option<&Value>) -> Option<String> {
    match value? {
        Value::String(s) => Some(s.clone()),
        Value::Object(o) => o.get("content").and_then(Value::as_str).map(str::to_string),
        _ => None,
    }
}

/// The fast tokenizer's JSON for CLIP's vocabulary and merges.
/// `pad` is the pad token when it is neither the start nor the end token: the slow tokenizer
/// treats it as special, so SD 2.x's `!` is always its own token wherever it appears.
fn clip_tokenizer_json(
    vocab: Value,
    merges: Vec<String>,
    start_id: u32,
    end_id: u32,
    pad: Option<(u32, String)>,
) -> Value {
    let special = |id: u32, content: &str| json!({"id": id, "content": content, "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true});
    let mut added = vec![special(start_id, START_TOKEN), special(end_id, END_TOKEN)];
    if let Some((id, content)) = pad.filter(|(id, _)| *id != start_id && *id != end_id) {
        added.push(special(id, &content));
    }
    json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": added,
        "normalizer": {"type": "Sequence", "normalizers": [
            {"type": "NFC"},
            {"type": "Replace", "pattern": {"Regex": "\\s+"}, "content": " "},
            {"type": "Lowercase"}
        ]},
        "pre_tokenizer": {"type": "Sequence", "pretokenizers": [
            {"type": "Split", "pattern": {"Regex": "'s|'t|'re|'ve|'m|'ll|'d|[\\p{L}]+|[\\p{N}]|[^\\s\\p{L}\\p{N}]+"}, "behavior": "Removed", "invert": true},
            {"type": "ByteLevel", "add_prefix_space": false, "trim_offsets": true, "use_regex": false}
        ]},
        "post_processor": {"type": "RobertaProcessing", "sep": [END_TOKEN, end_id], "cls": [START_TOKEN, start_id], "trim_offsets": false, "add_prefix_space": false},
        "decoder": {"type": "ByteLevel", "add_prefix_space": true, "trim_offsets": true, "use_regex": true},
        "model": {"type": "BPE", "dropout": null, "unk_token": END_TOKEN, "continuing_subword_prefix": "", "end_of_word_suffix": "</w>", "fuse_unk": false, "byte_fallback": false, "vocab": vocab, "merges": merges}
    })
}

impl ClipTokenizer {
    /// Reads a diffusers `tokenizer/` folder.
    pub fn load(dir: &Path) -> Result<ClipTokenizer, SdError> {
        if !dir.is_dir() {
            return Err(file_err(dir, "no tokenizer folder"));
        }
        let specials = read_json(&dir.join("special_tokens_map.json"))?;
        let config = read_json(&dir.join("tokenizer_config.json"))?;
        let pad_name = token_name(specials.as_ref().and_then(|s| s.get("pad_token")))
            .or_else(|| token_name(config.as_ref().and_then(|c| c.get("pad_token"))));
        let fast = dir.join("tokenizer.json");
        let tokenizer = if fast.is_file() {
            Tokenizer::from_file(&fast).map_err(|e| file_err(&fast, format!("not a tokenizer: {e}")))?
        } else {
            let vocab_path = dir.join("vocab.json");
            let merges_path = dir.join("merges.txt");
            let vocab = read_json(&vocab_path)?
                .ok_or_else(|| file_err(dir, "neither tokenizer.json nor vocab.json + merges.txt"))?;
            let ids = vocab.as_object().ok_or_else(|| file_err(&vocab_path, "not a token -> id map"))?;
            let id_of = |name: &str| {
                ids.get(name)
                    .and_then(Value::as_u64)
                    .map(|i| i as u32)
                    .ok_or_else(|| file_err(&vocab_path, format!("no {name} token")))
            };
            let (start_id, end_id) = (id_of(START_TOKEN)?, id_of(END_TOKEN)?);
            let text = std::fs::read_to_string(&merges_path).map_err(|e| file_err(&merges_path, e.to_string()))?;
            // The first line is a "#version" header; blank lines carry nothing.
            let merges: Vec<String> = text
                .lines()
                .filter(|l| !l.starts_with("#version") && !l.trim().is_empty())
                .map(str::to_string)
                .collect();
            if let Some(bad) = merges.iter().find(|m| m.split(' ').count() != 2) {
                return Err(file_err(&merges_path, format!("not a merge (two symbols): '{bad}'")));
            }
            let pad = match &pad_name {
                Some(name) => Some((id_of(name)?, name.clone())),
                None => None,
            };
            let json = clip_tokenizer_json(vocab, merges, start_id, end_id, pad).to_string();
            json.parse::<Tokenizer>()
                .map_err(|e| file_err(dir, format!("vocabulary and merges do not make a tokenizer: {e}")))?
        };
        let id = |name: &str| {
            tokenizer.token_to_id(name).ok_or_else(|| file_err(dir, format!("the vocabulary has no {name}")))
        };
        let (start_id, end_id) = (id(START_TOKEN)?, id(END_TOKEN)?);
        let pad_id = match pad_name {
            Some(name) => id(&name)?,
            None => end_id,
        };
        let max_length = config
            .as_ref()
            .and_then(|c| c.get("model_max_length"))
            .and_then(Value::as_u64)
            .filter(|&n| (2..=4096).contains(&n))
            .unwrap_or(77) as usize;
        Ok(ClipTokenizer { tokenizer, start_id, end_id, pad_id, max_length })
    }

    /// The prompt's tokens between the start and end tokens, unpadded.
    pub fn tokens(&self, prompt: &str) -> Result<Vec<u32>, SdError> {
        let encoding = self
            .tokenizer
            .encode(prompt, true)
            .map_err(|e| SdError::Unsupported(format!("cannot tokenize '{prompt}': {e}")))?;
        Ok(encoding.get_ids().to_vec())
    }

    /// The ids the text encoder reads: start, tokens, end, then padding to `max_length`
    /// (a prompt too long keeps its first tokens and the end token, as SD pipelines truncate).
    pub fn encode(&self, prompt: &str) -> Result<Vec<u32>, SdError> {
        let mut ids = self.tokens(prompt)?;
        if ids.len() > self.max_length {
            ids.truncate(self.max_length - 1);
            ids.push(self.end_id);
        }
        ids.resize(self.max_length, self.pad_id);
        Ok(ids)
    }
}

/// GPT-2's reversible map from bytes to printable characters, in CLIP's vocabulary order:
/// the printable ranges first, then the other bytes shifted past 255.
fn byte_symbols() -> Vec<char> {
    let printable = |b: u32| (33..=126).contains(&b) || (161..=172).contains(&b) || (174..=255).contains(&b);
    let shifted = (0..256u32).filter(|&b| !printable(b)).count() as u32;
    (0..256u32).filter(|&b| printable(b)).chain(256..256 + shifted).filter_map(char::from_u32).collect()
}

/// Writes a small CLIP tokenizer folder in the slow tokenizer's format: every byte symbol, alone
/// and with `</w>`, then `merges`' results, then the start and end tokens (CLIP's id order).
pub(crate) fn write_clip_tokenizer(dir: &Path, merges: &[(&str, &str)], pad_token: &str) -> Result<usize, SdError> {
    std::fs::create_dir_all(dir).map_err(|e| file_err(dir, e.to_string()))?;
    let mut vocab: Vec<String> = byte_symbols().iter().map(char::to_string).collect();
    vocab.extend(byte_symbols().iter().map(|c| format!("{c}</w>")));
    vocab.extend(merges.iter().map(|(a, b)| format!("{a}{b}")));
    vocab.push(START_TOKEN.into());
    vocab.push(END_TOKEN.into());
    let map: serde_json::Map<String, Value> = vocab.iter().enumerate().map(|(i, t)| (t.clone(), json!(i))).collect();
    let mut merges_text = String::from("#version: 0.2\n");
    for (a, b) in merges {
        merges_text.push_str(&format!("{a} {b}\n"));
    }
    let special =
        json!({"bos_token": START_TOKEN, "eos_token": END_TOKEN, "unk_token": END_TOKEN, "pad_token": pad_token});
    let config = json!({
        "tokenizer_class": "CLIPTokenizer", "model_max_length": 77, "do_lower_case": true, "errors": "replace",
        "add_prefix_space": false, "bos_token": START_TOKEN, "eos_token": END_TOKEN, "unk_token": END_TOKEN, "pad_token": pad_token
    });
    let files: [(PathBuf, String); 4] = [
        (dir.join("vocab.json"), Value::Object(map).to_string()),
        (dir.join("merges.txt"), merges_text),
        (dir.join("special_tokens_map.json"), special.to_string()),
        (dir.join("tokenizer_config.json"), config.to_string()),
    ];
    for (path, text) in files {
        crate::geometry::io::atomic_write(&path, |f| std::io::Write::write_all(f, text.as_bytes()))
            .map_err(|e| file_err(&path, e.to_string()))?;
    }
    Ok(vocab.len())
}
