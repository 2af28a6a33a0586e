//! The builder names every kind of mismatch with its own variant, and models round-trip through
//! JSON with bit-identical predictions.

use ofm_dsl::model::{Affine, BuildError, ModelFileError, Normalisation};
use ofm_dsl::network::BindError;
use ofm_dsl::prelude::*;

fn throwing() -> ModelBuilder<Mlp, Outcome> {
    Model::builder()
        .objects(Latents::per_object(2))
        .observed(Features::new(&["angle", "spin"]))
        .dynamics(Ensemble::of(
            3,
            Mlp::new([16, 64]).relu().reinject_latents(),
        ))
        .outcome(Outcome::from(Gaussian::heteroscedastic().min_scale(0.1)))
}

fn stacking() -> ModelBuilder<GraphNet, Outcome> {
    Model::builder()
        .objects(Latents::per_object(3))
        .observed(
            Features::per_object(&["dx", "dy", "dz", "x", "y", "z"])
                .objects(ObjectCount::Between { min: 2, max: 5 }),
        )
        .dynamics(Ensemble::of(2, GraphNet::above_to_below(16)))
        .outcome(Outcome::from(Bernoulli::logits()))
}

/// A user network with one output, μ = a · z.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
struct Linear {
    dim: usize,
}

impl Network for Linear {
    fn io(&self) -> IoDims {
        IoDims {
            globals: self.dim,
            object_features: 0,
            latent: self.dim,
            objects: ObjectCount::Exactly(1),
            outputs: 1,
        }
    }
    fn layout(&self) -> ParamLayout {
        ParamLayout::default()
    }
    fn init<R: rand::Rng + ?Sized>(&self, _: &mut R) -> Vec<f64> {
        Vec::new()
    }
    fn forward<D: Scalar>(&self, _: &[D], s: &Sample<'_, D>) -> Vec<D> {
        let mut mu = D::zero();
        for i in 0..self.dim {
            mu += s.globals[i] * s.latents[i];
        }
        vec![mu]
    }
}

#[test]
fn each_mismatch_has_its_own_variant() {
    assert_eq!(
        ModelBuilder::<Mlp, Outcome>::new().build().unwrap_err(),
        BuildError::Missing("objects")
    );
    assert_eq!(
        throwing()
            .objects(Latents::per_object(2).prior(Prior::diagonal(vec![0.0; 3], vec![1.0; 3])))
            .build()
            .unwrap_err(),
        BuildError::PriorDimension {
            prior: 3,
            latent: 2
        }
    );
    assert!(matches!(
        throwing()
            .objects(Latents::per_object(1).prior(Prior::diagonal(vec![0.0], vec![-1.0])))
            .build()
            .unwrap_err(),
        BuildError::Prior(_)
    ));
    // A Gaussian head reads two outputs; the user network gives one.
    assert_eq!(
        Model::builder()
            .objects(Latents::per_object(2))
            .observed(Features::new(&["a1", "a2"]))
            .dynamics(Ensemble::of(1, Linear { dim: 2 }))
            .outcome(Gaussian::heteroscedastic())
            .build()
            .unwrap_err(),
        BuildError::OutcomeWidth {
            likelihood_needs: 2,
            network_gives: 1
        }
    );
    // The user network reads 2 globals; the model observes 3.
    assert_eq!(
        Model::builder()
            .objects(Latents::per_object(2))
            .observed(Features::new(&["a1", "a2", "a3"]))
            .dynamics(Ensemble::of(1, Linear { dim: 2 }))
            .outcome(Gaussian::fixed(1.0))
            .build()
            .unwrap_err(),
        BuildError::Network(BindError::Mismatch {
            what: "globals",
            network: 2,
            model: 3
        })
    );
    // An MLP cannot take a variable number of objects.
    assert!(matches!(
        throwing()
            .observed(Features::per_object(&["x"]))
            .build()
            .unwrap_err(),
        BuildError::Network(BindError::ObjectCount { .. })
    ));
    assert!(matches!(
        throwing()
            .outcome(Outcome::from(Gaussian::fixed(0.0)))
            .build()
            .unwrap_err(),
        BuildError::Outcome(_)
    ));
    assert_eq!(
        throwing()
            .dynamics(Ensemble::of(0, Mlp::new([4])))
            .build()
            .unwrap_err(),
        BuildError::EmptyEnsemble
    );
    assert_eq!(
        throwing()
            .observed(Features::new(&["angle", "angle"]))
            .build()
            .unwrap_err(),
        BuildError::FeatureName {
            name: "angle".into()
        }
    );
    assert_eq!(
        stacking()
            .observed(Features::per_object(&["x"]).objects(ObjectCount::Between { min: 3, max: 2 }))
            .build()
            .unwrap_err(),
        BuildError::ObjectCount(ObjectCount::Between { min: 3, max: 2 })
    );
    assert!(matches!(
        throwing()
            .normalisation(Normalisation::identity(3, 0))
            .build()
            .unwrap_err(),
        BuildError::Normalisation(_)
    ));
    let mut model = throwing().build().unwrap();
    assert_eq!(
        model
            .set_posteriors(vec![DiagNormal::standard(2), DiagNormal::standard(3)])
            .unwrap_err(),
        BuildError::PosteriorDimension {
            object: 1,
            found: 3,
            expected: 2
        }
    );
    let n = model.net().n_params();
    assert_eq!(
        model
            .clone()
            .with_members(vec![vec![0.0; n + 1]])
            .unwrap_err(),
        BuildError::ParamCount {
            member: 0,
            found: n + 1,
            expected: n
        }
    );
    // A binary outcome is never rescaled.
    let mut norm = Normalisation::identity(0, 6);
    norm.outcome = Affine {
        shift: vec![0.5],
        scale: vec![1.0],
    };
    assert!(matches!(
        stacking().normalisation(norm).build().unwrap_err(),
        BuildError::Normalisation(_)
    ));
}

#[test]
fn members_are_independently_initialised_and_seeded() {
    let a = throwing().seed(7).build().unwrap();
    let b = throwing().seed(7).build().unwrap();
    let c = throwing().seed(8).build().unwrap();
    assert_eq!(a, b);
    assert_ne!(a.member_params(0), c.member_params(0));
    assert_ne!(a.member_params(0), a.member_params(1));
}

fn tower(k: usize) -> Transition {
    Transition {
        objects: (0..k).collect(),
        object_features: (0..6 * k).map(|i| 0.01 * i as f64 - 0.1).collect(),
        globals: vec![],
        outcome: 1.0,
    }
}

#[test]
fn json_round_trip_reproduces_predictions_bit_for_bit() {
    let mut model = throwing().seed(3).build().unwrap();
    model
        .set_posteriors(vec![
            DiagNormal::new(vec![0.1, -0.3], vec![0.2, 0.7]).unwrap(),
        ])
        .unwrap();
    model
        .set_normalisation(Normalisation {
            globals: Affine {
                shift: vec![0.78, 0.1],
                scale: vec![0.3, 5.7],
            },
            objects: Affine::identity(0),
            outcome: Affine {
                shift: vec![1.3],
                scale: vec![0.9],
            },
        })
        .unwrap();
    let t = Transition {
        objects: vec![0],
        object_features: vec![],
        globals: vec![0.9, -3.3],
        outcome: 1.7,
    };
    let back: Model<Mlp, Outcome> = Model::from_json(&model.to_json()).unwrap();
    assert_eq!(back, model);
    for m in 0..model.n_members() {
        let z = [0.123_456_789, -1.5];
        assert_eq!(
            model.outputs(m, &t, &z),
            back.outputs(m, &t, &z),
            "member {m}"
        );
    }

    let stack = stacking().seed(5).build().unwrap();
    let back: Model<GraphNet, Outcome> = Model::from_json(&stack.to_json()).unwrap();
    for k in 2..=5 {
        let z: Vec<f64> = (0..3 * k).map(|i| 0.1 * i as f64).collect();
        assert_eq!(
            stack.outputs(1, &tower(k), &z),
            back.outputs(1, &tower(k), &z)
        );
    }

    // A model file round-trips through the disk atomically too.
    let dir = std::env::temp_dir().join(format!("ofm-model-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.json");
    model.save(&path).unwrap();
    assert_eq!(Model::<Mlp, Outcome>::load(&path).unwrap(), model);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn corrupt_or_mismatched_files_are_errors() {
    let model = throwing().build().unwrap();
    let json = model.to_json();
    // Truncated.
    assert!(matches!(
        Model::<Mlp, Outcome>::from_json(&json[..json.len() / 2]),
        Err(ModelFileError::Parse { .. })
    ));
    // Another network type.
    assert!(matches!(
        Model::<GraphNet, Outcome>::from_json(&json),
        Err(ModelFileError::Parse { .. })
    ));
    // Wrong format tag.
    let other = json.replacen("ofm-model", "something-else", 1);
    assert!(matches!(
        Model::<Mlp, Outcome>::from_json(&other),
        Err(ModelFileError::Format { .. })
    ));
    // Weights of the wrong length: drop one parameter of member 0.
    let mut v: serde_json::Value = serde_json::from_str(&json).unwrap();
    v["model"]["ensemble"]["members"][0]
        .as_array_mut()
        .unwrap()
        .pop();
    assert!(matches!(
        Model::<Mlp, Outcome>::from_json(&v.to_string()),
        Err(ModelFileError::Invalid {
            source: BuildError::ParamCount { member: 0, .. },
            ..
        })
    ));
    // Missing file.
    assert!(matches!(
        Model::<Mlp, Outcome>::load("/nonexistent/model.json"),
        Err(ModelFileError::Io { .. })
    ));
}
