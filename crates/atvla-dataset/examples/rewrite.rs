//! Rewrites a LeRobot dataset with this crate's v3.0 writer (PNG frames in parquet):
//! `cargo run -p atvla-dataset --example rewrite -- SRC DST`. The fixture generator uses it to
//! check that `LeRobotDataset` reads what we write.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [src, dst] = args.as_slice() else {
        return Err("usage: rewrite SRC DST".into());
    };
    let ds = atvla_dataset::LeRobotDataset::open(src)?;
    let out = atvla_dataset::writer::rewrite(&ds, std::path::Path::new(dst))?;
    println!(
        "wrote {} frames in {} episodes to {}",
        ds.len(),
        ds.episodes.len(),
        out.display()
    );
    Ok(())
}
