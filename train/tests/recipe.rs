//! The committed recipe (`models/policy/train.toml`) is the shipped policy's: each stage gives
//! the trainer config its stage recorded (`models/policy/train_config_stageN.json`).

use std::path::Path;

use train::recipe::Recipe;
use train::TrainConfig;

#[test]
fn shipped_recipe_gives_the_recorded_stage_configs() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let path = root.join("models/policy/train.toml");
    let recipe = Recipe::from_toml_str(
        &std::fs::read_to_string(&path).expect("models/policy/train.toml"),
        "models/policy/train.toml",
    )
    .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(recipe.stage.len(), 5);
    for (i, stage) in recipe.stage.iter().enumerate() {
        let recorded_path = root.join(format!("models/policy/train_config_stage{}.json", i + 1));
        let recorded: TrainConfig =
            serde_json::from_str(&std::fs::read_to_string(&recorded_path).unwrap()).unwrap();
        // `kprl-train --seed 1`; the recorded runs started from folders of other names.
        let seed = 1 + stage.seed_offset.unwrap_or(i as u64);
        let mut ours = stage.train_config(recorded.arch.global_dim, seed, None);
        assert_eq!(
            stage.init_from.is_some(),
            recorded.init_from.is_some(),
            "{}",
            stage.name
        );
        ours.init_from = recorded.init_from.clone();
        assert_eq!(
            serde_json::to_value(&ours).unwrap(),
            serde_json::to_value(&recorded).unwrap(),
            "stage {:?} against {}",
            stage.name,
            recorded_path.display()
        );
    }
}
