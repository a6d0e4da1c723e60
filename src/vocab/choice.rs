//! Enums a user names by a word, in a config file and on the command line alike: one table of
//! each enum's values, names, other spellings and one-line help, so the CLI's choices are the
//! config's (the CLI builds its parsers from these tables; `tests/choices.rs` checks every
//! table against the enum's serde names).

/// One value of a [`Choice`] enum as a user writes it.
#[derive(Clone, Copy, Debug)]
pub struct Named<T: 'static> {
    pub value: T,
    /// The name configs and JSON use (serde's).
    pub name: &'static str,
    /// Other spellings accepted (kebab-case beside snake_case, older names).
    pub aliases: &'static [&'static str],
    /// One line for `--help`.
    pub help: &'static str,
}

/// An enum with a fixed set of named values.
pub trait Choice: Copy + PartialEq + Sized + 'static {
    /// Every value, in the order help lists them.
    const CHOICES: &'static [Named<Self>];

    /// The value named `text` (its name or an alias).
    fn from_name(text: &str) -> Option<Self> {
        Self::CHOICES
            .iter()
            .find(|c| c.name == text || c.aliases.contains(&text))
            .map(|c| c.value)
    }

    /// The name of `self`.
    fn choice_name(self) -> &'static str {
        Self::CHOICES
            .iter()
            .find(|c| c.value == self)
            .map_or("?", |c| c.name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Clone, Copy, Debug, PartialEq)]
    enum Colour {
        Red,
        DarkBlue,
    }

    impl Choice for Colour {
        const CHOICES: &'static [Named<Self>] = &[
            Named {
                value: Colour::Red,
                name: "red",
                aliases: &[],
                help: "",
            },
            Named {
                value: Colour::DarkBlue,
                name: "dark_blue",
                aliases: &["dark-blue"],
                help: "",
            },
        ];
    }

    #[test]
    fn names_and_aliases_find_their_value() {
        assert_eq!(Colour::from_name("red"), Some(Colour::Red));
        assert_eq!(Colour::from_name("dark_blue"), Some(Colour::DarkBlue));
        assert_eq!(Colour::from_name("dark-blue"), Some(Colour::DarkBlue));
        assert_eq!(Colour::from_name("Red"), None);
        assert_eq!(Colour::DarkBlue.choice_name(), "dark_blue");
    }
}
