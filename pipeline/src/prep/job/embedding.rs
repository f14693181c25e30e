//! The hand embedding a run uses: the config's file, the output's cache, or one made
//! afresh (and cached).

use crate::embed::{self, Embedding};
use crate::formats::{Error, Result};
use crate::geometry::geodesic::Surface;
use crate::hand::HandModels;
use crate::prep::config::PrepConfig;
use crate::store;
use std::path::Path;

pub(super) fn embedding_for(
    config: &PrepConfig,
    hands: &HandModels,
    out: &Path,
    note: &mut dyn FnMut(&str),
) -> Result<Embedding> {
    use embed::Correspondence;
    let template = &hands.right;
    let model_hash = embed::template_hash(&template.v_template, &template.faces);
    let cached = out.join("hand_embedding.parquet");
    let wanted = config.correspondence;
    if let Some(source) = &config.embedding {
        let stored = embed::read_parquet(source)?;
        let problem = if stored.template_hash != model_hash || stored.embedding.vertices != template.num_vertices() {
            Some("was made for another hand template".to_owned())
        } else if stored.correspondence != wanted {
            Some(format!("holds the {} representation, but the config asks for {wanted}", stored.correspondence))
        } else {
            None
        };
        if let Some(problem) = problem {
            return Err(Error::malformed("embedding", format!("{} {problem}", source.display())));
        }
        if source != &cached {
            write_embedding(&cached, &stored.embedding, wanted, &stored.config.unwrap_or_default(), &model_hash)?;
        }
        return Ok(stored.embedding);
    }
    let mut embedding = match wanted {
        // a table read off the template: cheap, made afresh every run
        Correspondence::Parts => embed::parts(&template.weights),
        Correspondence::Vertex => embed::vertex_coordinates(&template.v_template),
        Correspondence::Geodesic => {
            if store::is_file(&cached)? {
                let stored = embed::read_parquet(&cached)?;
                if stored.template_hash == model_hash
                    && stored.embedding.vertices == template.num_vertices()
                    && stored.correspondence == wanted
                    && stored.config.as_ref() == Some(&config.embedding_config)
                {
                    return Ok(stored.embedding);
                }
            }
            note("computing the hand embedding (geodesics + Adam); it is cached in the output for later runs");
            let surface = Surface::new(&template.v_template, &template.faces)
                .map_err(|e| Error::malformed("geodesic", e.to_string()))?;
            let geodesic = surface.all_pairs().map_err(|e| Error::malformed("geodesic", e.to_string()))?;
            embed::optimise(&geodesic, template.num_vertices(), &config.embedding_config, 1000, |_, _| {})
                .map_err(|e| Error::malformed("embedding", e.to_string()))?
        }
    };
    write_embedding(&cached, &embedding, wanted, &config.embedding_config, &model_hash)?;
    // use exactly what is stored (f32), so that a run reading the cache gives the same bits
    for v in &mut embedding.values {
        *v = f64::from(*v as f32);
    }
    Ok(embedding)
}

fn write_embedding(
    path: &Path,
    e: &Embedding,
    correspondence: embed::Correspondence,
    c: &embed::EmbedConfig,
    hash: &str,
) -> Result<()> {
    embed::write_parquet(path, e, correspondence, c, hash).map(|_| ())
}
