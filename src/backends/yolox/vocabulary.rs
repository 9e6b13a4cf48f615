//! A closed vocabulary: the classes a YOLOX model was trained on, and how a
//! run's free-text prompts (VisDrone-10 by default, or agent 1's refined
//! list) map onto them. A prompt that maps to no class is reported, never
//! silently dropped: what it names was not looked for.

use std::path::Path;

use super::super::BackendError;

/// The class names of the shipped model, in output order.
pub const COCO_CLASSES: &str = include_str!("../../../models/yolox_nano/coco_classes.txt");

/// Prompts that name a class in other words, as `(prompt, classes)`; both sides are
/// compared [`normalised`]. A class a model does not have is skipped, so the table
/// serves any class list. Documented in docs/backends.md ("The local detector").
pub const SYNONYMS: &[(&str, &[&str])] = &[
    // VisDrone-10 and other words for people.
    ("pedestrian", &["person"]),
    ("people", &["person"]),
    ("human", &["person"]),
    ("man", &["person"]),
    ("woman", &["person"]),
    ("child", &["person"]),
    ("children", &["person"]),
    ("kid", &["person"]),
    ("worker", &["person"]),
    ("cyclist", &["person", "bicycle"]),
    // Vehicles.
    ("motor", &["motorbike", "motorcycle"]),
    ("motorcycle", &["motorbike", "motorcycle"]),
    ("motorbike", &["motorbike", "motorcycle"]),
    ("scooter", &["motorbike", "motorcycle"]),
    ("moped", &["motorbike", "motorcycle"]),
    ("bike", &["bicycle"]),
    ("van", &["car", "truck"]),
    ("suv", &["car"]),
    ("automobile", &["car"]),
    ("pickup", &["truck"]),
    ("lorry", &["truck"]),
    (
        "vehicle",
        &["car", "truck", "bus", "motorbike", "motorcycle", "bicycle"],
    ),
    ("airplane", &["aeroplane", "airplane"]),
    ("aeroplane", &["aeroplane", "airplane"]),
    ("plane", &["aeroplane", "airplane"]),
    // Things on the ground of a yard.
    ("ball", &["sports ball"]),
    ("football", &["sports ball"]),
    ("soccer ball", &["sports ball"]),
    ("basketball", &["sports ball"]),
    ("tennis ball", &["sports ball"]),
    ("dog", &["dog"]),
    ("puppy", &["dog"]),
    ("kitten", &["cat"]),
    ("pet", &["dog", "cat"]),
    ("animal", &["dog", "cat", "bird", "horse", "sheep", "cow"]),
    ("bag", &["backpack", "handbag", "suitcase"]),
    ("luggage", &["suitcase"]),
    ("couch", &["sofa", "couch"]),
    ("sofa", &["sofa", "couch"]),
    ("plant", &["pottedplant", "potted plant"]),
    ("potted plant", &["pottedplant", "potted plant"]),
    ("flower pot", &["pottedplant", "potted plant"]),
    ("table", &["diningtable", "dining table"]),
    ("dining table", &["diningtable", "dining table"]),
    ("garden table", &["diningtable", "dining table"]),
    ("garden chair", &["chair"]),
    ("lawn chair", &["chair"]),
    ("parasol", &["umbrella"]),
    ("tv", &["tvmonitor", "tv"]),
];

/// A name as compared: lower case, letters and digits only ("Sports-Ball" → "sportsball").
pub fn normalised(name: &str) -> String {
    name.chars()
        .filter(|c| c.is_alphanumeric())
        .flat_map(char::to_lowercase)
        .collect()
}

/// The classes of a model, in its output order.
#[derive(Debug, Clone, PartialEq)]
pub struct Vocabulary {
    classes: Vec<String>,
    normalised: Vec<String>,
}

/// The prompts of one pass resolved onto the classes.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Resolved {
    /// `(class, label)`: each class looked for once, labelled with the first prompt
    /// (trimmed, lower-cased) that named it.
    pub wanted: Vec<(usize, String)>,
    /// The prompts (trimmed) that name no class.
    pub unseen: Vec<String>,
}

impl Vocabulary {
    /// The shipped model's 80 COCO classes.
    pub fn coco() -> Self {
        Self::parse(COCO_CLASSES).expect("the shipped class list is valid")
    }

    /// One class name a line; blank lines are skipped.
    pub fn parse(text: &str) -> Result<Self, String> {
        let classes: Vec<String> = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .map(str::to_string)
            .collect();
        if classes.is_empty() {
            return Err("names no class".into());
        }
        let normalised: Vec<String> = classes.iter().map(|c| normalised(c)).collect();
        Ok(Self { classes, normalised })
    }

    /// `--detector-classes FILE`.
    pub fn from_file(path: &Path) -> Result<Self, BackendError> {
        let text = std::fs::read_to_string(path).map_err(|e| {
            BackendError::Unavailable(format!("cannot read the detector classes {}: {e}", path.display()))
        })?;
        Self::parse(&text)
            .map_err(|why| BackendError::Unavailable(format!("the detector classes {} {why}", path.display())))
    }

    pub fn len(&self) -> usize {
        self.classes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.classes.is_empty()
    }

    pub fn name(&self, class: usize) -> &str {
        &self.classes[class]
    }

    /// The classes `prompt` names: the class of that name, else the synonym table's,
    /// else the same for the prompt without a plural `s`/`es`.
    pub fn classes_of(&self, prompt: &str) -> Vec<usize> {
        let key = normalised(prompt);
        if key.is_empty() {
            return Vec::new();
        }
        let found = self.lookup(&key);
        if !found.is_empty() {
            return found;
        }
        for suffix in ["es", "s"] {
            if let Some(singular) = key.strip_suffix(suffix).filter(|s| s.len() > 1) {
                let found = self.lookup(singular);
                if !found.is_empty() {
                    return found;
                }
            }
        }
        Vec::new()
    }

    fn lookup(&self, key: &str) -> Vec<usize> {
        let mut found: Vec<usize> = self.index_of(key).into_iter().collect();
        for (_, classes) in SYNONYMS.iter().filter(|(prompt, _)| normalised(prompt) == key) {
            for class in classes.iter().filter_map(|c| self.index_of(&normalised(c))) {
                if !found.contains(&class) {
                    found.push(class);
                }
            }
        }
        found
    }

    fn index_of(&self, key: &str) -> Option<usize> {
        self.normalised.iter().position(|n| n == key)
    }

    /// Which classes `prompts` look for, and which prompts name none.
    pub fn resolve(&self, prompts: &[String]) -> Resolved {
        let mut resolved = Resolved::default();
        for prompt in prompts {
            let classes = self.classes_of(prompt);
            if classes.is_empty() {
                let shown = prompt.trim().to_string();
                if !shown.is_empty() && !resolved.unseen.contains(&shown) {
                    resolved.unseen.push(shown);
                }
                continue;
            }
            for class in classes {
                if !resolved.wanted.iter().any(|(c, _)| *c == class) {
                    resolved.wanted.push((class, super::super::detections::label(prompt)));
                }
            }
        }
        resolved
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(vocabulary: &Vocabulary, prompt: &str) -> Vec<String> {
        vocabulary
            .classes_of(prompt)
            .into_iter()
            .map(|c| vocabulary.name(c).to_string())
            .collect()
    }

    #[test]
    fn the_shipped_list_has_the_80_coco_classes_in_output_order() {
        let coco = Vocabulary::coco();
        assert_eq!(coco.len(), 80);
        assert_eq!(coco.name(0), "person");
        assert_eq!(coco.name(32), "sports ball");
        assert_eq!(coco.name(79), "toothbrush");
    }

    #[test]
    fn the_visdrone_prompts_map_onto_coco_and_the_tricycle_is_reported() {
        let coco = Vocabulary::coco();
        let prompts: Vec<String> = crate::pipeline::options::VISDRONE_PROMPTS
            .iter()
            .map(|s| s.to_string())
            .collect();
        let resolved = coco.resolve(&prompts);
        let wanted: Vec<(&str, &str)> = resolved
            .wanted
            .iter()
            .map(|(c, label)| (coco.name(*c), label.as_str()))
            .collect();
        assert_eq!(
            wanted,
            [
                ("person", "person"),
                ("bicycle", "bicycle"),
                ("car", "car"),
                ("truck", "van"),
                ("bus", "bus"),
                ("motorbike", "motor"),
            ]
        );
        assert_eq!(resolved.unseen, ["awning-tricycle"]);
    }

    #[test]
    fn synonyms_plurals_case_and_punctuation_resolve() {
        let coco = Vocabulary::coco();
        assert_eq!(names(&coco, "Pedestrians"), ["person"]);
        assert_eq!(names(&coco, "ball"), ["sports ball"]);
        assert_eq!(names(&coco, "Sports-Ball"), ["sports ball"]);
        assert_eq!(names(&coco, "van"), ["car", "truck"]);
        assert_eq!(names(&coco, "motorcycle"), ["motorbike"]);
        assert_eq!(names(&coco, "potted plants"), ["pottedplant"]);
        assert_eq!(names(&coco, "buses"), ["bus"]);
        assert!(names(&coco, "garden hose").is_empty());
        assert!(names(&coco, "landing pad with H").is_empty());
        assert!(names(&coco, "  ").is_empty());
    }

    #[test]
    fn a_class_is_looked_for_once_under_the_first_prompt_naming_it() {
        let coco = Vocabulary::coco();
        let prompts = [
            "People".to_string(),
            "person".into(),
            "garden hose".into(),
            "garden hose".into(),
        ];
        let resolved = coco.resolve(&prompts);
        assert_eq!(resolved.wanted, [(0, "people".to_string())]);
        assert_eq!(resolved.unseen, ["garden hose"]);
    }

    #[test]
    fn synonyms_serve_other_class_lists() {
        let custom = Vocabulary::parse("motorcycle\ncouch\n\nperson\n").unwrap();
        assert_eq!(custom.len(), 3);
        assert_eq!(names(&custom, "motor"), ["motorcycle"]);
        assert_eq!(names(&custom, "sofa"), ["couch"]);
        assert_eq!(names(&custom, "van"), Vec::<String>::new());
        assert!(Vocabulary::parse("\n \n").is_err());
    }
}
