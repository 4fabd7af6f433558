//! A small least-recently-used cache with a byte budget, for what a dataset decodes once and
//! reads many times (a row group's encoded images, a video span's decoded frames).

use std::sync::{Arc, Mutex};

/// Entries kept in use order (the most recent last) while their bytes fit `budget`; one entry
/// is always kept, however large. Shared between the loader's workers behind a mutex; a
/// poisoned lock is treated as a miss, so a panicked reader costs speed, not data.
pub(crate) struct ByteLru<K, V> {
    inner: Mutex<Entries<K, V>>,
    budget: usize,
}

struct Entries<K, V> {
    items: Vec<(K, Arc<V>, usize)>,
    bytes: usize,
}

impl<K: PartialEq, V> ByteLru<K, V> {
    pub(crate) fn new(budget: usize) -> Self {
        Self {
            inner: Mutex::new(Entries {
                items: Vec::new(),
                bytes: 0,
            }),
            budget,
        }
    }

    /// The entry for `key`, now the most recently used.
    pub(crate) fn get(&self, key: &K) -> Option<Arc<V>> {
        let mut c = self.inner.lock().ok()?;
        let i = c.items.iter().position(|(k, _, _)| k == key)?;
        let item = c.items.remove(i);
        let v = item.1.clone();
        c.items.push(item);
        Some(v)
    }

    /// Keeps `value` (`bytes` large) for `key`, dropping the least recently used entries until
    /// the rest fit the budget.
    pub(crate) fn insert(&self, key: K, value: Arc<V>, bytes: usize) {
        let Ok(mut c) = self.inner.lock() else { return };
        if let Some(i) = c.items.iter().position(|(k, _, _)| *k == key) {
            let (_, _, b) = c.items.remove(i);
            c.bytes -= b;
        }
        c.items.push((key, value, bytes));
        c.bytes += bytes;
        while c.bytes > self.budget && c.items.len() > 1 {
            let (_, _, b) = c.items.remove(0);
            c.bytes -= b;
        }
    }

    #[cfg(test)]
    fn keys(&self) -> Vec<K>
    where
        K: Clone,
    {
        self.inner
            .lock()
            .map(|c| c.items.iter().map(|(k, _, _)| k.clone()).collect())
            .unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_the_recently_used_within_the_budget() {
        let c = ByteLru::new(10);
        c.insert(1, Arc::new("a"), 4);
        c.insert(2, Arc::new("b"), 4);
        assert_eq!(c.get(&1).as_deref(), Some(&"a"));
        // 4 + 4 + 4 > 10: the least recently used (2, since 1 was just read) goes.
        c.insert(3, Arc::new("c"), 4);
        assert_eq!(c.keys(), vec![1, 3]);
        assert!(c.get(&2).is_none());
        // Re-inserting a key replaces it and counts its bytes once.
        c.insert(3, Arc::new("c2"), 4);
        assert_eq!(c.keys(), vec![1, 3]);
        assert_eq!(c.get(&3).as_deref(), Some(&"c2"));
        // An entry larger than the budget is kept alone.
        c.insert(4, Arc::new("big"), 50);
        assert_eq!(c.keys(), vec![4]);
    }
}
