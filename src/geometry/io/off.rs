//! OFF (SHREC'07 style): polygons fan-triangulated, COFF colours.

use super::file::*;
use super::ply::push_polygon;
use crate::geometry::mesh::Mesh;
use glam::Vec3;
use std::fs;
use std::io::{BufRead, BufReader, Write};
use std::path::Path;
pub(super) fn read_off(path: &Path) -> Result<Mesh, MeshIoError> {
    let file = fs::File::open(path).map_err(io_err(path))?;
    let mut lines = Vec::new();
    for line in BufReader::new(file).lines() {
        let line = line.map_err(|e| parse_err(path, Format::Off, format!("unreadable text ({e})")))?;
        let content = line.split('#').next().unwrap_or("").trim().to_string();
        if !content.is_empty() {
            lines.push(content);
        }
    }
    let mut it = lines.iter();
    let first = it.next().ok_or_else(|| parse_err(path, Format::Off, "no header"))?;
    let mut header_tokens: Vec<&str> = first.split_whitespace().collect();
    let keyword = header_tokens.remove(0);
    let with_color = match keyword {
        "OFF" => false,
        "COFF" => true,
        _ if keyword.starts_with("OFF") => {
            // "OFF5 3 0" style: counts glued to the keyword.
            header_tokens.insert(0, &keyword[3..]);
            false
        }
        _ => return Err(parse_err(path, Format::Off, format!("expected 'OFF', found '{keyword}'"))),
    };
    let counts_line;
    let counts: Vec<&str> = if header_tokens.len() >= 2 {
        header_tokens
    } else {
        counts_line = it.next().ok_or_else(|| parse_err(path, Format::Off, "missing vertex/face counts"))?;
        counts_line.split_whitespace().collect()
    };
    let parse_count = |s: Option<&&str>, what: &str| -> Result<usize, MeshIoError> {
        s.and_then(|s| s.parse::<usize>().ok()).ok_or_else(|| parse_err(path, Format::Off, format!("bad {what} count")))
    };
    let nv = parse_count(counts.first(), "vertex")?;
    let nf = parse_count(counts.get(1), "face")?;
    let mut mesh = Mesh::default();
    let mut colors = Vec::new();
    for i in 0..nv {
        let line =
            it.next().ok_or_else(|| parse_err(path, Format::Off, format!("file ends after {i} of {nv} vertices")))?;
        let vals: Vec<f32> = line
            .split_whitespace()
            .map(|t| t.parse::<f32>())
            .collect::<Result<_, _>>()
            .map_err(|_| parse_err(path, Format::Off, format!("vertex {i}: not a number in '{line}'")))?;
        if vals.len() < 3 {
            return Err(parse_err(path, Format::Off, format!("vertex {i} has {} coordinates", vals.len())));
        }
        mesh.positions.push(Vec3::new(vals[0], vals[1], vals[2]));
        if with_color {
            let c = |k: usize| vals.get(k).copied().unwrap_or(1.0);
            // COFF colours are 0..255 integers or 0..1 floats.
            let scale = if vals[3..].iter().any(|&v| v > 1.0) { 1.0 / 255.0 } else { 1.0 };
            colors.push([c(3) * scale, c(4) * scale, c(5) * scale]);
        }
    }
    for fi in 0..nf {
        let line =
            it.next().ok_or_else(|| parse_err(path, Format::Off, format!("file ends after {fi} of {nf} faces")))?;
        let mut toks = line.split_whitespace();
        let n: usize = toks
            .next()
            .and_then(|t| t.parse().ok())
            .ok_or_else(|| parse_err(path, Format::Off, format!("face {fi}: bad vertex count")))?;
        let poly: Vec<i64> = toks
            .take(n)
            .map(|t| t.parse::<i64>())
            .collect::<Result<_, _>>()
            .map_err(|_| parse_err(path, Format::Off, format!("face {fi}: bad index in '{line}'")))?;
        if poly.len() != n {
            return Err(parse_err(path, Format::Off, format!("face {fi} lists {} of {n} indices", poly.len())));
        }
        push_polygon(&mut mesh.faces, &poly, nv, fi)
            .map_err(|problem| MeshIoError::Invalid { path: path.to_path_buf(), problem })?;
    }
    if with_color {
        mesh.colors = Some(colors);
    }
    Ok(mesh)
}

pub(super) fn write_off(mesh: &Mesh, path: &Path) -> Result<(), MeshIoError> {
    atomic_write(path, |w| {
        writeln!(w, "OFF")?;
        writeln!(w, "{} {} 0", mesh.positions.len(), mesh.faces.len())?;
        for p in &mesh.positions {
            writeln!(w, "{:?} {:?} {:?}", p.x, p.y, p.z)?;
        }
        for f in &mesh.faces {
            writeln!(w, "3 {} {} {}", f[0], f[1], f[2])?;
        }
        Ok(())
    })
    .map_err(io_err(path))
}
